"""Pipeline stages, one package per OS process: camera, inpaint, detect, track, servo, robot_sim, recorder."""
