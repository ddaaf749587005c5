"""Two wheel tracks of one road: left and right profiles with a realistic coherence.

A vehicle with left and right wheels (the full car) runs the left track under its left wheels
and the right track, a track width ``b`` [m] to the right, under its right wheels.  For a random
road (ISO 8608, a sum of harmonics) the right track is built per harmonic as

    w_R,i = A_i [rho_i sin(k_i x + phi_i) + sqrt(1 - rho_i^2) sin(k_i x + psi_i)]

with independent seeded phases psi_i, so both tracks have the same PSD and their cross-spectral
ratio is ``rho(n) = G_LR(n) / G(n)``.  ``rho`` is the one of a homogeneous isotropic surface whose
along-track PSD falls as n^-2 (ISO 8608's slope w = 2), Dodds & Robson (1973), "The description
of road surface roughness", J. Sound Vib. 31(2), 175-183:

    rho(n) = 2 pi n b K_1(2 pi n b)

(K_1 the modified Bessel function of the second kind): 1 at long wavelengths, ~0.5 at
n b = 0.2, ~0.03 at n b = 1.  Measured roads are often less coherent at long wavelengths than
isotropic ones (Bogsjö, "Coherence of road roughness in left and right wheel-path", Vehicle
System Dynamics 46 (2008) 599-609, proposes a parametric fit); the isotropic model is the
standard closed form without fitted constants.  Deterministic roads (bump, sine, a CSV) are the
same across the road: both tracks are the one profile; two measured tracks
(``tracks:LEFT:RIGHT``, :class:`~halfcar_opt.engine.roads.TwoTrackRoad`) are used as given.
"""

from __future__ import annotations

import math

import numpy as np

from halfcar_opt.engine.roads import HarmonicRoad, ISO8608Road, Road, TwoTrackRoad
from halfcar_opt.errors import UserError

#: Seed offset of the right track's independent phases (so they differ from the left's).
RIGHT_SEED_OFFSET = 7919


def isotropic_coherence(n: np.ndarray, track_width: float) -> np.ndarray:
    """rho(n) = 2 pi n b K_1(2 pi n b) [-] at spatial frequencies n [cycles/m], b [m]."""
    from scipy.special import k1

    z = 2.0 * math.pi * np.asarray(n, dtype=float) * float(track_width)
    return np.where(z > 0, z * k1(np.where(z > 0, z, 1.0)), 1.0)


def right_track(road: HarmonicRoad, track_width: float, seed: int) -> HarmonicRoad:
    """The right track of a harmonic road ``road`` (the left track), ``track_width`` [m] away."""
    if not (math.isfinite(track_width) and track_width > 0):
        raise UserError(f"track width must be a finite number > 0 m, got {track_width}")
    rho = isotropic_coherence(road.frequencies, track_width)
    psi = np.random.default_rng(seed + RIGHT_SEED_OFFSET).uniform(0.0, 2 * math.pi, rho.size)
    z = rho * np.exp(1j * road.phases) + np.sqrt(np.clip(1 - rho**2, 0, None)) * np.exp(1j * psi)
    out = HarmonicRoad(road.amplitudes * np.abs(z), road.frequencies, np.angle(z), road.fade_in)
    out.name = f"{road.name} (right track)"
    out.description = (
        f"right track of {road.description}, {track_width:g} m to the side, "
        "isotropic coherence (Dodds & Robson 1973)"
    )
    return out


def track_of(road: Road, side: str, track_width: float) -> Road:
    """The profile under the ``side`` ('left' | 'right') wheels: an ISO 8608 road gets a second,
    coherent track (``road.track_width`` if the road text gave one, else ``track_width``); two
    measured tracks give their own."""
    if isinstance(road, TwoTrackRoad):
        return road.right if side == "right" else road.left
    if side != "right" or not isinstance(road, ISO8608Road):
        return road
    return right_track(road, road.track_width or track_width, road.seed)
