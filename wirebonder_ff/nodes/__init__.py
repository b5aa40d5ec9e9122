"""ROS 2 nodes of wirebonder_ff: thin wrappers around :mod:`wirebonder_ff.core`."""
