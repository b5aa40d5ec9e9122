"""
bringup: plant_simulator, controller and ilc_learner in one process, one executor.

The same nodes and parameters as the three separate executables (a
``--params-file`` applies per node name); no inter-process transport on the servo
path, which makes lockstep trials faster.
"""

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

from .controller import ControllerNode
from .ilc_learner import IlcLearnerNode
from .plant_simulator import PlantSimulatorNode

__all__ = ['main']


def main(args=None):
    """Run the three nodes in one multi-threaded executor."""
    rclpy.init(args=args)
    nodes = []
    try:
        try:
            nodes = [PlantSimulatorNode(), ControllerNode(), IlcLearnerNode()]
        except ValueError as err:
            print(f'[ERROR] cannot start: {err}', flush=True)
            return 1
        executor = MultiThreadedExecutor(num_threads=6)
        for node in nodes:
            executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            if hasattr(node, 'close'):
                node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
