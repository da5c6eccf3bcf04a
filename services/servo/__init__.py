"""The servo stage: adaptive image-based visual servoing with an online, encoder-free Jacobian estimate."""
