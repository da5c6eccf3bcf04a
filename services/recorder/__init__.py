"""recorder: every ``keyservo/<rig>/**`` sample into one MCAP file."""
