"""The load bench's protocol variants: each takes exactly its one load away from the bench
protocol, and the result still loads as a protocol."""

from __future__ import annotations

import pytest

from study_server.bench.load import VARIANTS, protocol_variant
from study_server.bench.server import bench_protocol
from study_server.server.protocol import load_protocol


def _conditions(tmp_path, variant):
    p = load_protocol(protocol_variant(bench_protocol(tmp_path), variant), allow_outside=True)
    return {k: (c.c_emp, c.finetune) for k, c in p.conditions.items()}, p.pause_s


def test_each_variant_takes_away_its_load_only(tmp_path):
    assert _conditions(tmp_path, "bench") == ({"emp": (0.001, True), "noemp": (0.001, True)}, 0.5)
    assert _conditions(tmp_path, "study") == ({"emp": (0.001, True), "noemp": (0.0, True)}, 1.5)
    no_ft = ({"emp": (0.001, False), "noemp": (0.001, False)}, 0.5)
    assert _conditions(tmp_path, "no_finetune") == no_ft
    assert _conditions(tmp_path, "no_bonus") == ({"emp": (0.0, True), "noemp": (0.0, True)}, 0.5)
    assert set(VARIANTS) == {"bench", "study", "no_finetune", "no_bonus"}
    with pytest.raises(SystemExit, match="load_protocol must be one of"):
        protocol_variant(bench_protocol(tmp_path), "light")
