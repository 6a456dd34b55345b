"""Schedule.with_overrides: the command-line edits of a schedule (``--set`` / ``--drop``)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from mitsuface.fit.schedule import Schedule, default_schedule, load_schedule

EDITS = ["fine.iterations=7", "*.spp=3", "coarse.lr.shape=1", "medium.weights.image_pixels=120",
         "fine.weights.sigma_rho.offsets=0.05", "medium.free-=expression", "light.free+=shape,focal",
         "fine.spp_grad=none", "coarse.n_shape=12", "fine.weights.adaptive_sigma=false",
         "light.rise_tolerance=0.2", "coarse.free=[shape, rotation]"]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(v)  # strings and lists of names


def _to_toml(d: dict) -> str:
    """``Schedule.to_dict``'s layout as TOML text (scalars first, then the sub-tables)."""
    lines = []
    for st in d["stage"]:
        lines.append("[[stage]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in st.items() if not isinstance(v, dict)]
        lines.append("[stage.learning_rates]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in st["learning_rates"].items()]
        lines.append("[stage.weights]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in st["weights"].items() if not isinstance(v, dict)]
        lines.append("[stage.weights.sigma_rho]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in st["weights"]["sigma_rho"].items()]
    return "\n".join(lines) + "\n"


def test_overrides_applied_and_round_trip(tmp_path):
    base = default_schedule(256)
    s = base.with_overrides(EDITS, drops=["align", "segments"])
    by = {st.name: st for st in s.stages}
    assert list(by) == ["light", "coarse", "medium", "fine"]
    assert by["fine"].iterations == 7 and type(by["fine"].iterations) is int
    assert all(st.spp == 3 for st in s.stages)
    assert by["coarse"].learning_rate("shape") == 1.0 and type(by["coarse"].learning_rates["shape"]) is float
    assert by["medium"].weights.image_pixels == 120
    assert by["fine"].weights.sigma_rho["offsets"] == 0.05 and by["fine"].weights.sigma_rho["gains"] == 0.5
    assert "expression" not in by["medium"].free
    assert by["light"].free == base.stages[0].free + ("shape", "focal")
    assert by["fine"].spp_grad is None and by["coarse"].n_shape == 12
    assert by["fine"].weights.adaptive_sigma is False and by["light"].rise_tolerance == 0.2
    assert by["coarse"].free == ("shape", "rotation")
    # the untouched fields stay, and the original schedule is unchanged
    assert by["medium"].weights.albedo_ratio_px == base.stages[2].weights.albedo_ratio_px
    assert by["light"].learning_rate("light") == 0.06
    assert base.stages[3].iterations == 40 and len(base.stages) == 6
    # written as TOML by to_dict's layout and read back: the same schedule
    path = tmp_path / "edited.toml"
    path.write_text(_to_toml(s.to_dict()))
    assert load_schedule(path) == s
    # no edits: the same schedule
    assert base.with_overrides([], []) == base


@pytest.mark.parametrize("sets, drops, match", [
    (["fien.spp=2"], [], r"no stage named 'fien' \(stages: light, coarse"),
    (["segments.spp=2"], ["segments"], "no stage named 'segments'"),
    ([], ["nope", "fine"], "cannot drop 'nope'"),
    (["fine.iteration=3"], [], "unknown key 'iteration'; keys: name, iterations"),
    (["fine.weights.sigma=1"], [], "unknown key 'weights.sigma'"),
    (["fine.lr.wings=1"], [], "unknown variable 'wings'"),
    (["fine.weights.sigma_rho.glow=1"], [], "unknown variable 'glow'"),
    (["fine.free+=wings"], [], r"unknown free variables \['wings'\]"),
    (["fine.spp=2.5"], [], "spp must be an integer, found 2.5"),
    (["fine.iterations=many"], [], "iterations must be an integer, found 'many'"),
    (["fine.segmented=1"], [], "segmented must be true or false, found 1"),
    (["fine.weights.adaptive_sigma=1"], [], "adaptive_sigma must be true or false"),
    (["fine.lr.shape=fast"], [], "lr.shape must be a number, found 'fast'"),
    (["fine.n_shape=4.5"], [], "n_shape must be an integer or none"),
    (["fine.iterations=-1"], [], "iterations must be >= 0"),
    (["fine.learning_rates=3"], [], "unknown key 'learning_rates'"),
    (["fine.spp"], [], "expected STAGE.KEY=VALUE"),
    (["fine=3"], [], "expected STAGE.KEY=VALUE"),
])
def test_bad_overrides_name_the_culprit(sets, drops, match):
    with pytest.raises(ValueError, match=match) as e:
        default_schedule(256).with_overrides(sets, drops)
    if sets:
        assert repr(sets[0]) in str(e.value)  # the edit is named


def test_dropping_every_stage_is_refused():
    s = Schedule(tuple(default_schedule(64).stages[:2]))
    with pytest.raises(ValueError, match="leaves no stage"):
        s.with_overrides(drops=["light", "coarse"])


def test_fit_set_edits_the_schedule_and_a_bad_edit_is_refused_before_any_work(tmp_path):
    """``mitsuface fit --set``: FitOptions carries the edits into the schedule every fit and
    batch job uses; a bad edit exits 2 with one line naming it, and writes nothing."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from mitsuface.results.run import FitOptions, fit_schedule

    opts = FitOptions.from_args(SimpleNamespace(schedule_set=["align.shape_gate=none", "*.iterations=3"]))
    s = fit_schedule(opts)
    assert opts.schedule_set == ("align.shape_gate=none", "*.iterations=3")
    assert all(st.shape_gate is None and st.iterations == 3 for st in s.stages)
    assert fit_schedule(FitOptions()) == default_schedule(256)

    data = Path(__file__).resolve().parents[1] / "mitsuface" / "data"
    out = tmp_path / "f"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "fit", str(data / "astronaut.png"), "--landmarks",
                        str(data / "astronaut.pts"), "--out", str(out), "--set", "align.shape_gat=1"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("mitsuface: error: --set:") and "unknown key 'shape_gat'" in line, r.stderr
    assert not out.exists()
