"""The driver layer every arm driver shares, and the drivers built on it.

``layer.py`` is the part every driver shares: it subscribes ``servo/command``, refuses and counts bad commands,
clips to the velocity limit, keeps the 0.25 s watchdog, publishes ``robot/state`` and ``robot/status``, holds on a
fault with the reason and recovers or reconnects. A driver is the small part that talks to its arm: an
:class:`~services.driver.arm.Arm` (read the state, send velocities, stop, recover), or a
:class:`~services.driver.position.PositionArm` for an arm that takes position targets. ``franky.py`` drives a
Franka through franky (``python -m services.driver.franky``, ``keyservo run driver franky``); robot_sim is built
on the same layer.
"""

# ``keyservo run driver KIND`` and ``keyservo up --driver KIND``: each kind is a module with ``main(argv)``.
KINDS: dict[str, str] = {"franky": "services.driver.franky"}
