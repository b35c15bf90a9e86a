"""Fuzzing every reader of user files (issue 23): structure-aware
mutations with fixed checksums (tests/io/fuzz.py), a fixed seed, and the
saved corpus of the inputs that broke the readers before.

``make test`` runs ARCS_FUZZ_TEST_N inputs (default 10,000, about 20 s);
``make fuzz`` runs far more with a new seed.
"""

from __future__ import annotations

import gzip
import os
import sys
from pathlib import Path

import pytest

from arcs.errors import ArcsError
from tests.io import fuzz

N = int(os.environ.get("ARCS_FUZZ_TEST_N", "10000"))
CORPUS = sorted(Path(fuzz.CORPUS).glob("*/*.gz"))


def test_fuzz_every_reader():
    res = fuzz.fuzz(N, seed=1, out=sys.stderr)
    tried = sum(t.tried for t in res.values())
    assert tried >= N - len(res)
    for t in res.values():
        # the mutations reach both outcomes: some inputs are accepted, and
        # some are rejected with a typed error (MTData2 has no typed rejection:
        # a bad message is skipped and counted)
        assert t.tried > 100
        if t.name != "mtdata2":
            assert 0 < t.rejected < t.tried, t.name
    bad = {t.name: [m for _, m, _ in t.failures[:3]] for t in res.values() if t.failures}
    assert not bad, bad


def test_fuzz_mutations_reach_the_decoders():
    # with the checksums fixed, most mutated SICK streams still hold
    # telegrams that pass the XOR: the decoder, not the framing, sees them
    import numpy as np

    from arcs.io.sick import decode_stream

    rng = np.random.default_rng(3)
    decoded = 0
    for _ in range(200):
        data = fuzz.make_cola(rng)
        ends, t, gaps = fuzz._cut_records(rng, data)
        try:
            ss = decode_stream(data, ends, t, gaps)
        except ArcsError:
            continue
        decoded += ss.stats.telegrams > ss.stats.checksum_failures
    assert decoded > 100


@pytest.mark.parametrize("path", CORPUS, ids=[f"{p.parent.name}/{p.name}" for p in CORPUS])
def test_fuzz_corpus(path):
    data = gzip.decompress(path.read_bytes())
    try:
        fuzz.replay(path.parent.name, data)
    except ArcsError as err:
        assert str(err)        # a message the user can read


def test_corrupt_scale_is_no_echo_not_nan():
    """A DIST1 scale that is NaN or infinite (a corrupt f32 with a good XOR)
    gives 'no echo', not NaN ranges nor a numpy warning."""
    import warnings

    import numpy as np

    from arcs.io.sick import decode_stream, encode_scans

    for scale in (float("nan"), float("inf")):
        data = bytes(encode_scans(telegram_counter=[0, 1], scan_counter=[0, 1],
                                  time_since_startup_us=[1000, 21000], time_of_transmission_us=[1500, 21500],
                                  scan_freq_hz=50.0, meas_freq_hz=27000.0, start_angle_deg=-45.0,
                                  step_deg=0.5, dist1=np.full((2, 5), 1000), dist_scale=scale))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ss = decode_stream(data, np.array([len(data)]), np.array([1_773_483_300_000_000_000]), ())
        assert len(ss) == 2 and np.all(ss.ranges_mm == 0.0)
