"""The ROS 2 message types keyservo reads and writes, and one typestore that holds them all.

Standard types come from ``rosbags``' copy of the ROS 2 interfaces (``sensor_msgs/msg/Image``,
``sensor_msgs/msg/CompressedImage``, ``sensor_msgs/msg/JointState``, ``std_msgs/msg/Float64MultiArray``).
Three small types have no standard counterpart; their ``.msg`` text below is stored in every bag the export
writes (the MCAP storage keeps each channel's definition), so ``rosbags``, Foxglove or any MCAP reader decodes
them without keyservo:

* ``keyservo_msgs/msg/Keypoints``: one frame's image keypoints (detected, tracked, truth or goal) with
  visibility, confidence and tracking status, at float64 precision, under a header stamped with the frame's
  capture time. No standard message carries named 2-D image points with those per-point fields: a
  ``geometry_msgs/Polygon`` is float32 with no visibility, a ``sensor_msgs/PointCloud2`` would need a field
  layout every reader has to be told about, and ``vision_msgs`` is not part of a base ROS 2 install;
* ``keyservo_msgs/msg/ServoStatus``: the servo's phase, error, condition number and Jacobian estimate;
* ``keyservo_msgs/msg/Stamps``: the keyservo header (frame ``seq``, per-stage stamps, joint names) of a message
  sent in a standard type that has no room for it, on the topic ``<topic>/stamps``: its i-th message describes
  the i-th message on ``<topic>``.
"""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
KEYPOINTS = "keyservo_msgs/msg/Keypoints"
SERVO_STATUS = "keyservo_msgs/msg/ServoStatus"
STAMPS = "keyservo_msgs/msg/Stamps"

STAMPS_SUFFIX = "/stamps"     # the sidecar topic of a standard-typed topic: <topic>/stamps

KEYPOINTS_MSG = """\
# The image keypoints of one camera frame, in OpenCV pixel convention (x right, y down, a pixel's centre at
# integer coordinates).
std_msgs/Header header   # stamp: the frame's capture time; frame_id: the camera
uint64 seq               # the camera frame the points derive from
string kind              # detect, track, truth or goal
string[] names           # the keypoint names, by index (the rig's markers)
float64[] x              # px, one per keypoint; a keypoint that is not visible may be NaN
float64[] y              # px
bool[] visible
float32[] confidence     # 0..1
uint8[] status           # MEASURED, PREDICTED, GATED or MISSING (the tracker's verdict; detect: measured or missing)
uint32 image_width       # the image the points were found in; 0 when not given
uint32 image_height
float64[] jacobian       # truth only: the true image Jacobian dp/dq, row-major, 2K rows of jacobian_cols
uint32 jacobian_cols     # 0 when there is no Jacobian
string[] stamp_stages    # each stage's wall-clock stamp (capture, camera, inpaint, detect, track), in ns
int64[] stamp_ns
uint8 MEASURED=0
uint8 PREDICTED=1
uint8 GATED=2
uint8 MISSING=3
"""

SERVO_STATUS_MSG = """\
# The servo's state after one step.
std_msgs/Header header   # stamp: the capture time of the frame the step used
uint64 seq               # that camera frame
string phase             # idle, excite, servo, converged or hold
float64 error_px         # |e| over the control features, px
float64 cond             # condition number of the Jacobian estimate
string reason            # why the servo holds (empty unless phase is hold)
float64[] jhat           # the Jacobian estimate, row-major, jhat_cols columns; empty when not sent
uint32 jhat_cols
float64[] dq             # the commanded joint velocity, rad/s; empty when not sent
float64[] feature_error  # e = p - p*, px; empty when not sent
string[] stamp_stages
int64[] stamp_ns
"""

STAMPS_MSG = """\
# The keyservo header of the message with the same index on the topic this one's name extends (<topic>/stamps).
std_msgs/Header header   # stamp: the same as the described message's stamp
uint64 seq               # the camera frame it derives from
string[] stamp_stages    # each stage's wall-clock stamp, in ns
int64[] stamp_ns
string[] names           # for a Float64MultiArray command: the joint of each value
"""

DEFINITIONS = {KEYPOINTS: KEYPOINTS_MSG, SERVO_STATUS: SERVO_STATUS_MSG, STAMPS: STAMPS_MSG}


@cache
def typestore() -> Typestore:
    """The ROS 2 interfaces (rosbags' latest store) plus the keyservo_msgs types."""
    store = get_typestore(Stores.LATEST)
    for name, text in DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store
