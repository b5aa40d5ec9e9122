"""
bringup: plant_simulator, controller and ilc_learner in one process, one executor.

The same nodes and parameters as the three separate executables (a
``--params-file`` applies per node name); no inter-process transport on the servo
path.
"""

from .common import run_nodes
from .controller import ControllerNode
from .ilc_learner import IlcLearnerNode
from .plant_simulator import PlantSimulatorNode

__all__ = ['main']


def main(args=None):
    """Run the three nodes in one multi-threaded executor."""
    return run_nodes([PlantSimulatorNode, ControllerNode, IlcLearnerNode], args, threads=6)


if __name__ == '__main__':
    raise SystemExit(main())
