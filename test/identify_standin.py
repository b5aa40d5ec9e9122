"""
Run the ilc_learner node with a minimal stand-in for ``FeedforwardLearner.identify``.

Only for test/test_nodes_identify.py, and only while
:class:`wirebonder_ff.core.learning.FeedforwardLearner` has no ``identify`` of its
own (it comes with the core's identification in learning.py; then the test runs the
installed ``ilc_learner`` and this file is unused). The stand-in runs one excitation
trial (:func:`wirebonder_ff.core.identification.design_excitation` at its defaults,
a saturation guess of 10 A, the controller's u_max) through the backend and fits it
with :func:`wirebonder_ff.core.identification.identify`; it does not update the
learner's model itself: the node applies the result as its parameters.
"""

import sys

from wirebonder_ff.core import learning
from wirebonder_ff.core.identification import design_excitation, identify


class StandInResult:
    """The IdentificationResult of the core with ``as_parameters`` (the learner's contract)."""

    def __init__(self, result):
        self.result = result

    def as_dict(self):
        """Return the ``identification`` entry."""
        return self.result.as_dict()

    def as_parameters(self):
        """Return the learner parameters of the identified model."""
        modes = self.result.flex_modes
        return {'model.mass': self.result.mass, 'model.damping': self.result.damping,
                'model.flex_frequency_hz': [f for f, _ in modes],
                'model.flex_damping': [z for _, z in modes]}


def stand_in_identify(learner, backend, progress=None):
    """One excitation trial, the core fit (see the module docstring)."""
    ex = design_excitation(backend.sample_time, 10.0, backend.u_max)
    if progress is not None:
        progress('excitation', samples=ex.design.samples)
    record = backend.run_excitation(ex.r, ex.f)
    return StandInResult(identify(ex.design, record, learner.nominal_model.motor_constant))


if __name__ == '__main__':
    if not hasattr(learning.FeedforwardLearner, 'identify'):
        learning.FeedforwardLearner.identify = stand_in_identify
    from wirebonder_ff.nodes.ilc_learner import main
    sys.exit(main(sys.argv))
