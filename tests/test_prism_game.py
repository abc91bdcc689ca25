"""The adversarial export (cfabs.store.prism.write_game / export_game): Storm's robust value equals cfabs's max-min.

Storm (stormpy, an independent model checker) solves the interval-MDP encoding of the game; the references are
cfabs's own max-min programmes (cfabs.dp.streamed). The joint PRISM export of the store, checked with a plain
Pmin/Pmax, lets the controller choose the neighbours' ŵ too and overstates the value: shown below.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from spec_texts import STORE_M2

from cfabs.dp.safety import safe_cells
from cfabs.dp.streamed import reach_avoid_dp, safety_dp, stream_reducer
from cfabs.errors import UsageError
from cfabs.spec import parse_spec
from cfabs.store import load_abstraction, write_abstraction
from cfabs.store.game import export_game
from cfabs.store.prism import game_state

stormpy = pytest.importorskip("stormpy", reason="stormpy (optional test dependency) is not installed")

ATOL = 1e-9


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    d = tmp_path_factory.mktemp("game") / "m"
    write_abstraction(parse_spec(STORE_M2), d, workers=1)
    return load_abstraction(d)


def _storm(path, prop_text: str, n: int, index: int = 0) -> np.ndarray:
    model = stormpy.build_model_from_drn[stormpy.Interval](str(path))
    prop = stormpy.parse_properties(prop_text)[index]
    res = stormpy.model_checking(model, prop, only_initial_states=False,
                                 uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST)
    return np.array([res.get_value(s) for s in range(n)])


@pytest.mark.parametrize("T", [1, 4])
def test_safety_of_the_state_set_equals_cfabs(store, tmp_path, T):
    """1 − robust Pmin [F<=2T "unsafe"] = safety_dp's value[0] at every cell, both subsystems (n_u = 1 and 3)."""
    export_game(store, tmp_path / "g", horizon=T)
    worst = 0.0
    for k, (name, mdp) in enumerate(store.items()):
        nx = mdp.shape[0]
        stem = tmp_path / "g" / f"{k:03d}-{name}"
        storm = 1.0 - _storm(f"{stem}.game.drn", (stem.parent / f"{stem.name}.game.props").read_text(), nx)
        _, value = safety_dp(mdp, np.ones(nx, dtype=bool), T)
        np.testing.assert_allclose(storm, value[0], rtol=0, atol=ATOL)
        assert 0.05 < value[0].min() < 0.99  # a value that is neither trivial nor saturated
        worst = max(worst, float(np.abs(storm - value[0]).max()))
    assert worst < ATOL


def test_safety_of_a_box_and_reach_avoid_equal_cfabs(store, tmp_path):
    """With safe / target / avoid cells: the props file's two properties against safety_dp and reach_avoid_dp."""
    T = 3
    safe, target, avoid = {}, {}, {}
    for name, mdp in store.items():
        g = mdp.state_grid
        safe[name] = safe_cells(g, np.array([[-0.7, 0.8]]))
        target[name] = safe_cells(g, np.array([[0.2, 0.5]]))
        avoid[name] = safe_cells(g, np.array([[-1.0, -0.6]]))
    export_game(store, tmp_path / "g", horizon=T, safe=safe, target=target, avoid=avoid)
    for k, (name, mdp) in enumerate(store.items()):
        nx = mdp.shape[0]
        stem = tmp_path / "g" / f"{k:03d}-{name}"
        props = (stem.parent / f"{stem.name}.game.props").read_text()
        _, v_safe = safety_dp(mdp, safe[name], T)
        np.testing.assert_allclose(1.0 - _storm(f"{stem}.game.drn", props, nx, 0), v_safe[0], rtol=0, atol=ATOL)
        _, v_ra = reach_avoid_dp(stream_reducer(mdp), target[name], avoid[name], T)
        storm_ra = _storm(f"{stem}.game.drn", props, nx, 1)
        np.testing.assert_allclose(storm_ra, v_ra[0], rtol=0, atol=ATOL)
        assert np.all(storm_ra[target[name]] == 1.0) and np.all(storm_ra[avoid[name] & ~target[name]] == 0.0)
        assert 0.0 < v_ra[0][~target[name] & ~avoid[name]].max() < 1.0


def test_plain_pmax_on_the_joint_export_overstates_the_value(tmp_path, store):
    """The store's prism export numbers an action (ŵ, ν̂) jointly: a plain Pmin of exit lets the controller pick ŵ.

    Its safety value 1 − Pmin^joint is ≥ the max-min value everywhere and strictly larger somewhere (x1: the
    unstable subsystem, whose neighbour term D·ŵ moves the mean by up to 0.4).
    """
    T = 3
    write_abstraction(parse_spec(STORE_M2), tmp_path / "p", format="prism", workers=1)
    export_game(store, tmp_path / "g", horizon=T)
    gaps = {}
    for k, (name, mdp) in enumerate(store.items()):
        nx = mdp.shape[0]
        joint = stormpy.build_model_from_explicit(str(tmp_path / "p" / f"{k:03d}-{name}.storm.tra"),
                                                  str(tmp_path / "p" / f"{k:03d}-{name}.storm.lab"))
        res = stormpy.model_checking(joint, stormpy.parse_properties(f'Pmin=? [F<={T} "sink"]')[0],
                                     only_initial_states=False)
        joint_safe = 1.0 - np.array([res.get_value(s) for s in range(nx)])
        stem = tmp_path / "g" / f"{k:03d}-{name}"
        game_safe = 1.0 - _storm(f"{stem}.game.drn", (stem.parent / f"{stem.name}.game.props").read_text(), nx)
        _, value = safety_dp(mdp, np.ones(nx, dtype=bool), T)
        np.testing.assert_allclose(game_safe, value[0], rtol=0, atol=ATOL)
        assert np.all(joint_safe >= game_safe - ATOL)
        gaps[name] = float(np.max(joint_safe - game_safe))
    assert gaps["x1"] > 0.05 and gaps["x2"] > 1e-3, gaps


def test_files_say_what_the_states_are(store, tmp_path):
    """.sta: header, representative points (float repr, read back exactly), the sink named; DRN sizes; legend."""
    export_game(store, tmp_path / "g", horizon=2, init={"x1": [10]})
    for k, (name, mdp) in enumerate(store.items()):
        nx, nw, nu, _ = mdp.shape
        stem = tmp_path / "g" / f"{k:03d}-{name}"
        sta = (stem.parent / f"{stem.name}.sta").read_text().splitlines()
        assert sta[0] == "(x)" and sta[-1] == f"{nx}:(outside)" and len(sta) == nx + 2
        pts = np.array([float(ln.split(":(")[1].rstrip(")")) for ln in sta[1:-1]])
        assert [int(ln.split(":")[0]) for ln in sta[1:-1]] == list(range(nx))
        np.testing.assert_array_equal(pts, mdp.state_grid.centres()[:, 0])
        model = stormpy.build_model_from_drn[stormpy.Interval](f"{stem}.game.drn")
        assert model.nr_states == nx + 1 + nx * nw * nu and model.nr_choices == nx * nu + 1 + nx * nw * nu
        assert set(model.labeling.get_states("sink")) == {nx}
        assert set(model.labeling.get_states("cell")) == set(range(nx))
        if name == "x1":
            assert set(model.labeling.get_states("init")) == {10}
        leg = json.loads((stem.parent / f"{stem.name}.game.json").read_text())
        assert leg["shape"] == list(mdp.shape) and leg["states"]["sink"] == nx
        assert leg["states"]["choice_first"] == game_state(nx, nw, nu, 0, 0, 0)
        assert len(leg["inputs"]) == nu and len(leg["internal_inputs"]) == nw
        # the choice state of (x̂, ŵ, ν̂) carries T(· | x̂, ŵ, ν̂): one row read back from the DRN text
        ix, iw, iu = nx // 2, nw - 1, nu - 1
        s = int(game_state(nx, nw, nu, ix, iw, iu))
        text = (stem.parent / f"{stem.name}.game.drn").read_text()
        block = text.split(f"\nstate {s}\n")[1].split("\nstate ")[0].splitlines()[1:]
        row = np.zeros(nx + 1)
        for ln in block:
            t, iv = ln.strip().split(" : ")
            lo, hi = (float(v) for v in iv.strip("[]").split(", "))
            assert lo == hi
            row[int(t)] = lo
        np.testing.assert_array_equal(row, mdp.transition(ix, iw, iu))


def test_bad_masks_and_horizon_are_refused(store, tmp_path):
    nx = store["x1"].shape[0]
    with pytest.raises(UsageError, match=f"expected {nx} booleans"):
        export_game(store, tmp_path / "a", horizon=2, safe={"x1": np.ones(nx - 1, dtype=bool)})
    with pytest.raises(UsageError, match="subsystem names"):
        export_game(store, tmp_path / "b", horizon=2, target={"nope": np.ones(nx, dtype=bool)})
    with pytest.raises(UsageError, match="at least 1"):
        export_game(store, tmp_path / "c", horizon=0)
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_cli_prism_writes_the_game_beside_the_store(tmp_path):
    """`cfabs abstract --format prism` writes OUT/game/ (T = the spec's horizon); the store itself still loads."""
    from typer.testing import CliRunner

    from cfabs.cli import app

    spec = tmp_path / "spec.yaml"
    spec.write_text(STORE_M2)
    r = CliRunner().invoke(app, ["abstract", str(spec), "--out", str(tmp_path / "m"), "--format", "prism", "-j", "1"])
    assert r.exit_code == 0, r.output
    assert "game" in r.output and "jointly" in " ".join(r.output.split())
    ab = load_abstraction(tmp_path / "m")
    assert ab.verified
    name, mdp = next(iter(ab.items()))
    nx = mdp.shape[0]
    props = (tmp_path / "m" / "game" / f"000-{name}.game.props").read_text()
    assert f'F<={2 * parse_spec(STORE_M2).horizon} "unsafe"' in props
    storm = 1.0 - _storm(tmp_path / "m" / "game" / f"000-{name}.game.drn", props, nx)
    _, value = safety_dp(mdp, np.ones(nx, dtype=bool), parse_spec(STORE_M2).horizon)
    np.testing.assert_allclose(storm, value[0], rtol=0, atol=ATOL)
    init = json.loads((tmp_path / "m" / "manifest.json").read_text())["subsystems"][0]["init_states"]
    model = stormpy.build_model_from_drn[stormpy.Interval](str(tmp_path / "m" / "game" / f"000-{name}.game.drn"))
    assert sorted(model.labeling.get_states("init")) == init


def test_prism_writer_sta_with_a_grid(tmp_path):
    """PrismWriter(grid=...) lists representative points and names the sink (the store's .sta, once write.py passes it)."""
    from cfabs.network.grid import BoxGrid
    from cfabs.store.prism import PrismWriter

    grid = BoxGrid(lo=np.array([-1.0, 0.0]), widths=np.array([0.5, 0.25]), counts=np.array([4, 2]))
    w = PrismWriter(tmp_path, "s", (8, 1, 1, 9), [0], (4, 2), grid=grid)
    w.close()
    sta = (tmp_path / "s.sta").read_text().splitlines()
    assert sta[0] == "(x0,x1)" and sta[1] == "0:(-0.75,0.125)" and sta[2] == "1:(-0.75,0.375)" and sta[-1] == "8:(outside)"
