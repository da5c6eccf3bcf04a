"""detect: keypoints from images. Backends share :class:`services.detect.backends.KeypointBackend`."""
