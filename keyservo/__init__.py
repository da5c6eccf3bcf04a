"""keyservo: camera-only visual servoing of a robot arm from keypoints a learned detector finds on its body.

Services exchange msgpack messages over Zenoh (``services/``); every stream is recorded to MCAP. This package
holds the offline tools and the ``keyservo`` CLI: scoring a recorded run (``keyservo.evaluate.score``) and drawing its
report (``keyservo.evaluate.report``).
"""
