"""The implausible-return gate: returns no scanner produces as measurements
(no echo, outside the measuring range, dazzled at full-scale RSSI); the
pipeline marks them as noise, and the EKF never uses them
(:func:`gate_implausible`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.mixed.config import MixedConfig, _resolve


def gate_implausible(scanset, sensor_cfg=None, options=None, config: MixedConfig | None = None):
    """Returns no scanner produces as measurements.

    Parameters
    ----------
    scanset : arcs.io.sick.ScanSet
        ``ranges_mm`` float64[S, B] (0 = no echo), ``rssi`` float32[S, B]
        or None, ``rssi_bits``.
    sensor_cfg : arcs.session.SensorConfig, optional
        Its ``role`` selects the range limits.
    options : dict, optional
        See :func:`flag_mixed`.
    config : MixedConfig, optional
        Overrides ``sensor_cfg``/``options``.

    Returns
    -------
    bool[S, B]
        True where the beam is no echo (range 0 or not finite), outside
        ``[min_range_m, max_range_m]``, or dazzled (RSSI at the channel's
        full scale ``2**bits - 1``: 255 / FFFFh mean "dazzled" in SICK's
        LMDscandata listings).  Each gate honours its switch.
    """
    cfg = config if config is not None else _resolve(sensor_cfg, options)
    r = np.asarray(scanset.ranges_mm)
    if r.dtype.kind != "f":
        r = r.astype(np.float64)
    rssi = scanset.rssi
    dazzle = bool(cfg.gate_dazzle and rssi is not None)
    if dazzle:
        rssi = np.asarray(rssi)
        if rssi.shape != r.shape:
            raise ValueError(f"rssi shape {rssi.shape} differs from range shape {r.shape}")
        full = float(2 ** int(scanset.rssi_bits) - 1)
    else:
        rssi, full = np.zeros((1, 1), np.float32), 0.0
    bad = np.empty(r.shape, bool)
    _gate_kernel(r, rssi, bool(cfg.gate_no_echo), bool(cfg.gate_range), dazzle,
                 float(cfg.min_range_m), float(cfg.max_range_m), full, bad)
    return bad


@njit(cache=True, nogil=True)
def _gate_kernel(r_mm, rssi, no_echo, in_range, dazzle, r_min, r_max, full, bad):
    """The three gates of :func:`gate_implausible` in one pass over the beams."""
    for s in range(r_mm.shape[0]):
        for b in range(r_mm.shape[1]):
            v = r_mm[s, b]
            echo = v > 0
            x = False
            if no_echo and not (echo and np.isfinite(v)):
                x = True
            if in_range and echo:
                rm = v * 1e-3
                if rm < r_min or rm > r_max:
                    x = True
            if dazzle and rssi[s, b] >= full:
                x = True
            bad[s, b] = x
