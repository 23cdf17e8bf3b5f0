"""The paper's estimator, the bench's default (docs/control.md §2.6), and it with a higher gain.

``PaperEstimator`` ("paper"): the MIT-rule MRAS of ζ_o and ζ_c, one normalised step per
window (``mras.window_step``), with the paper's gain schedule: 0.12 until five events in a
row move ζ̂ by less than 0.01, then 0.03 (``mras.update``) [P].

``FastEstimator`` ("fast"): the same rule with a high gain of 0.3: 90 % of ζ̂ in 7–8
events instead of 16–17, with the same lift figures (docs/estimators.md).

The scenario's ``[identification] mras_gain``, if set, replaces either's high gain. The
numerics are in ``mras.py``; the windows, the delays and the checks are the core's
(``estimator.py`` says who does what).
"""

from __future__ import annotations

from services.cpu2_fast import mras
from services.cpu2_fast.estimator import Estimator, EstimatorSetup, EstimatorWindow, ZetaEstimate


class PaperEstimator(Estimator):
    """The MIT-rule MRAS with the paper's gain schedule (0.12, then 0.03 once ζ̂ settles) [P, §2.6]."""

    high_gain = mras.HIGH_GAIN
    """The MIT rule's gain until ζ̂ settles (the scenario's ``mras_gain`` replaces it)."""

    def __init__(self, setup: EstimatorSetup) -> None:
        super().__init__(setup)
        self.gain = setup.mras_gain if setup.mras_gain is not None else self.high_gain
        self.omega_n = setup.nominal.omega_n_rad_s
        self.open = mras.MrasState(zeta=setup.zeta_start)
        self.close = mras.MrasState(zeta=setup.zeta_start)

    def opening(self, window: EstimatorWindow) -> ZetaEstimate:
        self.open = self._step(self.open, window)
        return ZetaEstimate(self.open.zeta, self.open.converged)

    def closing(self, window: EstimatorWindow) -> ZetaEstimate:
        self.close = self._step(self.close, window)
        return ZetaEstimate(self.close.zeta, self.close.converged)

    def _step(self, state: mras.MrasState, w: EstimatorWindow) -> mras.MrasState:
        step = mras.window_step(state.zeta, self.omega_n, w.measured_y, w.y0, w.v0, w.u_height, w.pulse_s,
                                w.t_first_s, w.dt_s)
        return mras.update(state, step, self.gain)


class FastEstimator(PaperEstimator):
    """The paper's MIT rule with a high gain of 0.3: 90 % of ζ̂ in 7–8 events instead of 16–17."""

    high_gain = 0.3
