"""robot_sim: the simulated arm's driver. ``sim.py`` holds the MuJoCo physics (velocity-servoed joints,
watchdog, saturation, joint limits); the service wraps it to subscribe ``servo/command`` and publish
``robot/state``."""
