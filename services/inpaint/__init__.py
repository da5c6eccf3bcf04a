"""inpaint: ``camera/image`` → ``inpaint/image`` (occlusion removal before detection)."""
