"""camera: publishes ``camera/image`` (and ``camera/truth`` in sim). Backends: sim, video."""
