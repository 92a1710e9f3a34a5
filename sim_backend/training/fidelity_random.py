"""The training lines' error sources, randomised over a fidelity profile's ranges (issue 15, item 2).

A profile gives one value per error source (sim_backend/fidelity: a noise std, a latency, a relaxation
fraction, ...); its range for training is the span from the ideal cell's value to the profile's. Each training
line draws its own profile from that span, per source group (`ft`, `robot`, `tissue`, `phantom`, ... every group
of SOURCE_GROUPS): with probability 1/2 the group at the profile's own values, otherwise every parameter of the
group at ideal + s (profile - ideal), one s ~ U(0, 1) for the group (a whole-cycle parameter rounded). So the
network sees the bench itself on half the lines of each source, and everything between the ideal cell and it;
each line's cell then draws the sources' random values (signs, offsets, noise) from its own seed as any cell does.

A draw is a pure function of (profile, line seed), from its own generator (`[seed, 7004]`): the lines stay
reproducible bit for bit, and with the ideal profile every draw is the ideal profile itself (the lines, and the
weights, of training without randomisation).
"""

from __future__ import annotations

import numpy as np

from sim_backend.fidelity.profile import SCHEMA, SOURCE_GROUPS, Entry, FidelityProfile, load_profile

AT_PROFILE_PROBABILITY = 0.5  # chance that a line has a group at the profile's own values


def group_scales(seed: int) -> dict[str, float]:
    """{group: s in [0, 1]} of one line: 1 (the profile) with probability AT_PROFILE_PROBABILITY, else U(0, 1)."""
    rng = np.random.default_rng([int(seed), 7004])
    out = {}
    for group in SOURCE_GROUPS:
        at_profile = rng.random() < AT_PROFILE_PROBABILITY
        s = float(rng.uniform(0.0, 1.0))  # drawn either way: a group's draw does not shift the next group's
        out[group] = 1.0 if at_profile else s
    return out


def _between(low: Entry, high: Entry, s: float, kind: str) -> Entry:
    if s == 1.0:  # the profile's values exactly (a + (b - a) need not be b in floating point)
        return high
    values = tuple(a + s * (b - a) for a, b in zip(low.value, high.value))
    if kind == "count":
        values = tuple(int(round(v)) for v in values)
    return Entry(values, high.unit, high.source, f"{s:.4f} of the way from ideal to the profile")


def randomised_profile(profile, seed: int) -> FidelityProfile:
    """The error sources of training line `seed` drawn between ideal and `profile` (name, file or profile);
    see the module docstring."""
    prof = load_profile(profile)
    ideal = load_profile("ideal")
    if prof.digest() == ideal.digest():
        return ideal
    scales = group_scales(seed)
    entries = {k: _between(ideal.entries[k], prof.entries[k], scales[k.split(".")[0]], SCHEMA[k].kind) for k in SCHEMA}
    return FidelityProfile(
        f"{prof.name} randomised ({seed})",
        f"training line {seed}: each source group between ideal and {prof.name}",
        entries,
        prof.origin,
    )
