"""
bringup: plant_simulator, controller and ilc_learner in one process.

The same nodes and parameters as the three separate executables (a
``--params-file`` applies per node name); plant and controller share one
single-threaded executor (no inter-process transport on the servo path), the
learner runs in a multi-threaded executor on its own thread.
"""

from .controller import ControllerNode
from .executors import run_nodes
from .ilc_learner import IlcLearnerNode
from .plant_simulator import PlantSimulatorNode

__all__ = ['main']


def main(args=None):
    """Run plant and controller on the main thread, the learner on a thread of its own."""
    return run_nodes([PlantSimulatorNode, ControllerNode], args, background=[IlcLearnerNode])


if __name__ == '__main__':
    raise SystemExit(main())
