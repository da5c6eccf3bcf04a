"""The simulated world: scenes from a rig's MJCF, rooms, textures, occluders."""
