"""
The processes of the node set (importable without rclpy).

The node names are defined here once: the node classes take their default names
from them, and everything that starts, finds or talks to the nodes uses them.
"""

__all__ = ['PLANT_SIMULATOR', 'CONTROLLER', 'ILC_LEARNER', 'NODE_NAMES']

PLANT_SIMULATOR = 'plant_simulator'
CONTROLLER = 'controller'
ILC_LEARNER = 'ilc_learner'
NODE_NAMES = (PLANT_SIMULATOR, CONTROLLER, ILC_LEARNER)
