"""Issue 33, item 3: the end of a run reads Q from the field block-chunk by block-chunk (deviation 126).

A streamed result (what ``taichi-cov run`` saves) writes the same coverage.npz, slices.npz and summary.json
as the result that gathers Q whole, and refuses to read Q once the simulation has stepped on.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from taichi_cov.files import results
from taichi_cov.step.simulation import Simulation
from tests.system.small_scenarios import small_dict
from taichi_cov.scenario import scenario_from_dict


def _wallless(path) -> dict:
    s = json.loads(path.read_text())
    return {k: v for k, v in s.items() if "seconds" not in k and "wall" not in k}


@pytest.mark.parametrize("coverage", [{"c_star": 3.0}, {"c_star": 3.0, "decay_rate": 0.01}])
def test_a_streamed_run_end_writes_the_files_the_whole_gather_writes(tmp_path, monkeypatch, coverage):
    sc = scenario_from_dict(small_dict("hybrid", time={"dt": 0.2, "t_final": 12.0, "log_every": 1.0},
                                       coverage=coverage), source="small")
    sim = Simulation(sc)
    streamed = sim.run(streamed=True)
    assert isinstance(streamed.blocks, results.StreamedBlocks)
    monkeypatch.setattr(results, "STREAM_BLOCKS", 7)  # several chunks, the last one short
    a = streamed.save(tmp_path / "streamed")
    b = sim.result().save(tmp_path / "whole")
    assert len(sim.field.layout.coords) > 2 * 7
    for name in ("coverage.npz", "slices.npz"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert _wallless(a / "summary.json") == _wallless(b / "summary.json")
    assert np.array_equal(streamed.blocks.q, sim.result().blocks.q)  # read whole on demand, the same Q


def test_a_streamed_result_refuses_to_read_q_after_the_simulation_steps_on(tmp_path):
    sc = scenario_from_dict(small_dict("hybrid", time={"dt": 0.2, "t_final": 4.0, "log_every": 1.0}),
                            source="small")
    sim = Simulation(sc)
    res = sim.run(streamed=True)
    sim.step(1)
    with pytest.raises(RuntimeError, match="take a result after each run"):
        res.save(tmp_path / "late")


@pytest.mark.parametrize("coverage", [{"c_star": 3.0}, {"c_star": 3.0, "decay_rate": 0.01}])
def test_the_chunked_raw_state_holds_the_bits_of_the_whole_payload_read(monkeypatch, coverage):
    from taichi_cov.kernels import host_io

    sc = scenario_from_dict(small_dict("hybrid", time={"dt": 0.2, "t_final": 6.0, "log_every": 1.0},
                                       coverage=coverage), source="small")
    sim = Simulation(sc)
    sim.run()
    f = sim.field
    q, tq = f._raw_blocks()  # the whole payload's words, as raw_state read them before deviation 127
    cells = f.layout.cells
    monkeypatch.setattr(host_io, "RAW_CHUNK_BLOCKS", 3)
    assert f.layout.n_blocks > 2 * 3
    raw = f.raw_state()
    assert raw["q"].dtype == q.dtype and raw["q"].tobytes() == q[cells].tobytes()
    assert np.count_nonzero(raw["q"]) > 0
    if f.decay:
        assert raw["updated"].tobytes() == tq[cells].tobytes()
        assert np.count_nonzero(raw["updated"]) > 0
    else:
        assert "updated" not in raw
