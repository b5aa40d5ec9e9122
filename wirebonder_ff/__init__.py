"""Wirebonder x-stage feedforward learning: NOILC, Wiener fit and ILC-BF as a ROS 2 node set."""

__version__ = '0.1.0'
