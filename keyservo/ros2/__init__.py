"""ROS 2 bags in and out (rosbag2, MCAP or sqlite3 storage, CDR), through the pure-Python ``rosbags`` package.

* :mod:`~keyservo.ros2.identify`: what a file given to a command is (a keyservo recording, a ROS 2 bag, another
  MCAP, something else), and the one line that says so when it is not what the command reads;
* :mod:`~keyservo.ros2.msgs`: the message definitions: the standard ROS 2 ones and the small ``keyservo_msgs``
  types that the export stores in its bags;
* :mod:`~keyservo.ros2.maps`: ``--map TOPIC=KEY``, and which ROS 2 types each keyservo stream takes;
* :mod:`~keyservo.ros2.from_ros` and :mod:`~keyservo.ros2.to_ros`: the conversions, one message at a time;
* :mod:`~keyservo.ros2.bag_reader`: a bag as a stream of keyservo messages (``import rosbag``, ``replay BAG``);
* :mod:`~keyservo.ros2.importer`, :mod:`~keyservo.ros2.exporter`, :mod:`~keyservo.ros2.inspect`: the commands
  ``keyservo import rosbag``, ``keyservo export ros2`` and ``keyservo inspect``.
"""
