"""The respiration estimate (rus_service.perception.respiration) against the simulated chest's truth.

`respiration_errors(cell, estimate)`: at every `every`-th frame the estimate kept after the first `settle_s` (the estimate
needs breaths to find its phase), the phase error (circular, cycles) of the estimate `state(t)` (with hindsight:
all frames, as a tactile line is corrected once swept; `_online`: the frames up to t, as published at t) against
the cell's true phase (sim_backend.cell.breathing: 0 at a breath's start, end-exhale), the displacement error
(base frame, m) of `displacement(t)` against the true displacement from end-exhale, and the amplitude error:
the estimate's ventral amplitude (the median rise from end-exhale to peak of the breaths it found) against the
true one over the same breaths (the truth's rise between the same end-exhale times). Figures in
cycles and mm.
"""

from __future__ import annotations

import numpy as np

from rus_service.perception.respiration import phase_error


def _spread(e: np.ndarray) -> dict:
    return {"median": float(np.median(e)), "mean": float(e.mean()), "p95": float(np.percentile(e, 95))}


def respiration_errors(cell, estimate, settle_s: float = 10.0, every: int = 5) -> dict:
    """Errors of `estimate` (a RespirationEstimate fed from `cell`) against the cell's breathing, at every
    `every`-th frame after settle_s; {} for a still chest or an estimate without a phase after settle_s."""
    breathing = cell.breathing
    t = np.asarray(estimate._t)
    if breathing is None or len(t) == 0:
        return {}
    t = t[t >= t[0] + settle_s][::every]
    states = [estimate.state(float(x)) for x in t]  # with hindsight (all frames): as the tactile lines are corrected
    online = [estimate.until(float(x)) for x in t]  # as published at t (the frames up to t)
    online_states = [o.state(float(x)) for o, x in zip(online, t)]
    have = np.array([s["phase"] is not None for s in states])
    have_online = np.array([s["phase"] is not None for s in online_states])
    if not have.any() or not have_online.any():
        return {}
    R = cell.phantom.T_base_phantom[:3, :3]
    truth = [breathing.state(float(x)) for x in t]
    phase_true = np.array([p for _, _, p in truth])
    d_true = np.array([R @ d for d, _, _ in truth])
    pe = np.abs(phase_error(np.array([s["phase"] for s, h in zip(states, have) if h]), phase_true[have]))
    pe_online = np.abs(
        phase_error(np.array([s["phase"] for s, h in zip(online_states, have_online) if h]), phase_true[have_online])
    )
    de = np.linalg.norm(estimate.displacement(t) - d_true, axis=1)
    de_online = np.linalg.norm(np.array([o.displacement(float(x))[0] for o, x in zip(online, t)]) - d_true, axis=1)
    # amplitude: the ventral rise from end-exhale to peak of every breath the estimate found, true against estimated
    t_all = np.asarray(estimate._t)
    z_true = np.array([breathing.state(float(x))[0][2] for x in t_all])
    t_ee, _ = estimate.end_exhales()
    rises = [z_true[(t_all >= lo) & (t_all <= hi)] for lo, hi in zip(t_ee[:-1], t_ee[1:])]
    amplitude_true = float(np.median([r.max() - r.min() for r in rises if len(r)])) if len(rises) else None
    amplitude = estimate.amplitude_m()
    period_true = np.diff([b.t_start_s for b in breathing.breaths if t_all[0] <= b.t_start_s <= t_all[-1]])
    return {
        "frames": len(t),
        "phase_error_online_cycles": _spread(pe_online),
        "displacement_error_online_mm": {
            "rms": float(np.sqrt((de_online**2).mean()) * 1e3),
            "p95": float(np.percentile(de_online, 95) * 1e3),
        },
        "phase_error_cycles": _spread(pe),
        "displacement_error_mm": {
            "rms": float(np.sqrt((de**2).mean()) * 1e3),
            "p95": float(np.percentile(de, 95) * 1e3),
        },
        "amplitude_mm": amplitude * 1e3,
        "amplitude_true_mm": None if amplitude_true is None else amplitude_true * 1e3,
        "amplitude_error_mm": None if amplitude_true is None else abs(amplitude - amplitude_true) * 1e3,
        "rate_hz": estimate.state(float(t[-1]))["rate_hz"],
        "rate_true_hz": 1.0 / float(np.median(period_true)) if len(period_true) else None,
    }
