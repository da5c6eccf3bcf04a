"""Fault injection for driver tests: a stand-in for the servo that streams one joint-velocity command on
``servo/command`` at ``--hz`` (10, the servo's rate) until it is killed. Run as
``python -m tests.drivers.commander --connect EP --names J1 J2 --qdot V1 V2``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from common import keys
from common.messages import JointCommand
from common.zenoh_session import ZenohSettings, open_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--rig", default=keys.DEFAULT_RIG)
    ap.add_argument("--names", nargs="+", required=True)
    ap.add_argument("--qdot", nargs="+", type=float, required=True)
    ap.add_argument("--hz", type=float, default=10.0)
    args = ap.parse_args()
    with open_session(ZenohSettings(mode="peer", connect=(args.connect,))) as session:
        pub = session.declare_publisher(keys.key(args.rig, keys.SERVO_COMMAND))
        seq, t = 0, time.monotonic()
        print("commanding", flush=True)
        while True:
            seq += 1
            cmd = JointCommand(seq=seq, names=args.names, qdot=np.array(args.qdot, float))
            cmd.stamp("servo")
            pub.put(cmd.encode())
            t += 1.0 / args.hz
            time.sleep(max(0.0, t - time.monotonic()))


if __name__ == "__main__":
    sys.exit(main())
