"""``keyservo arm``: a rig for any MJCF arm, and its detector (``arm train``: :mod:`keyservo.arm.train`)."""
