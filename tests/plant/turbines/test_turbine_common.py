"""The machinery both turbines share (plant.turbine_common) and the numba cache coherence."""

from __future__ import annotations

import importlib
import math
import os
import time
import uuid

import numpy as np
import pytest

from plant import turbine_common as tc
from plant.errors import ConfigError, PlantError, SignalError
from plant.gasturbine.family_plant import GasTurbineModel
from plant.gasturbine.plant import GasTurbinePlant
from plant.numba_cache import drop_stale_caches
from plant.turbojet.family_plant import TurbojetModel
from plant.turbojet.plant import TurbojetPlant


def test_map_speed_line_and_surge_flag():
    phi, surge = tc.map_flow(0.92, 0.13, 1.2, 0.6)
    assert surge == 0.0
    assert phi == pytest.approx(0.92 + 0.13 * math.sqrt(1.0 - 0.25))
    assert tc.map_flow(0.92, 0.13, 1.2, 1.2) == (0.92, 1.0)  # on the surge line: held
    assert tc.map_flow(0.92, 0.13, 1.2, 5.0) == (0.92, 1.0)
    # the ellipse passes through flow 1 at head 1
    a = tc.map_ellipse_a(0.92, 0.13)
    assert tc.map_flow(0.92, 0.13, a, 1.0)[0] == pytest.approx(1.0)


def test_rk4_helpers_integrate_exponential_decay_to_fourth_order():
    # dx/dt = -x, one RK4 step of h: x (1 - h + h^2/2 - h^3/6 + h^4/24)
    x = np.array([1.0, 2.0])
    h = 0.1
    k1, k2, k3, k4, xt = tc.rk4_buffers(2)
    k1[:] = -x
    tc.rk4_stage(xt, x, 0.5 * h, k1)
    k2[:] = -xt
    tc.rk4_stage(xt, x, 0.5 * h, k2)
    k3[:] = -xt
    tc.rk4_stage(xt, x, h, k3)
    k4[:] = -xt
    tc.rk4_update(x, h, k1, k2, k3, k4)
    g = 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24
    np.testing.assert_allclose(x, [g, 2 * g], rtol=1e-14)


def test_states_bad_checks_only_the_first_n():
    assert not tc.states_bad(np.array([1.0, 2.0, -1.0]), 2)
    assert tc.states_bad(np.array([1.0, 0.0, 1.0]), 2)
    assert tc.states_bad(np.array([np.nan, 1.0]), 1)


def test_parameter_dict_names_the_engine_and_the_key():
    with pytest.raises(ConfigError, match=r"unknown turbojet parameter\(s\) zz; known: a, b"):
        tc.parameter_dict("turbojet", ("a", "b"), {"a": 1.0, "b": 1.0}, {"zz": 1.0}, ())
    with pytest.raises(ConfigError, match=r"gas-turbine parameter b must be > 0, got -2\.0"):
        tc.parameter_dict("gas-turbine", ("a", "b"), {"a": 1.0, "b": 1.0}, {"b": -2}, ("b",))
    d = tc.parameter_dict("x", ("a", "b"), {"a": 1.0, "b": 1.0}, {"b": 3}, ("a", "b"))
    assert d == {"a": 1.0, "b": 3.0}
    assert tc.parameter_vector(d, ("b", "a")).tolist() == [3.0, 1.0]


@pytest.mark.parametrize(
    ("cls", "noun", "label", "key"),
    [
        (TurbojetPlant, "turbojet", "turbojet", "mach"),
        (GasTurbinePlant, "gas turbine", "gas-turbine", "load_mw"),
    ],
)
def test_both_plants_refuse_unknown_and_non_finite_inputs_and_clamp(cls, noun, label, key):
    p = cls()
    p.reset()
    with pytest.raises(SignalError, match=f"{noun} has no input 'nope'"):
        p.set_inputs({"nope": 1.0})
    with pytest.raises(SignalError, match=f"{label} input {key} must be finite"):
        p.set_inputs({key: math.inf})
    p.set_inputs({key: 1e9})
    assert p.inputs[key] == cls.INPUTS[key][2]
    # a step that is not a whole number of RK4 steps carries the remainder over
    t0 = p.time_s
    p.step(0.0025)
    p.step(0.0025)
    assert p.time_s - t0 == pytest.approx(0.005)


def test_unstable_step_error_names_the_engine():
    with pytest.raises(PlantError, match=r"gas-turbine integration unstable at t = 1\.0000 s"):
        tc.check_step_error("gas-turbine", 2, 0.9, 0.05, "a state became non-finite")
    tc.check_step_error("x", 0, 0.0, 0.001, "")  # 0 = no bad substep


@pytest.mark.parametrize(
    ("cls", "locked"),
    [(TurbojetModel, "pla_deg"), (GasTurbineModel, "load_mw")],
)
def test_safe_state_ignores_the_locked_demands(cls, locked):
    mdl = cls()
    mdl.safe_state()
    rep = mdl.set({locked: 10.0})
    assert rep.ignored == [locked]
    mdl.clear_safe_state()
    assert mdl.set({locked: 10.0}).ignored == []
    assert mdl.get([locked])[locked] == 10.0


def _write(path, text):
    path.write_text(text)
    return path


def test_stale_cache_of_a_kernel_is_dropped_when_a_module_it_compiles_in_changes(
    tmp_path, monkeypatch
):
    tag = uuid.uuid4().hex[:8]
    b = _write(
        tmp_path / f"nc_b_{tag}.py",
        "from numba import njit\n\n@njit(cache=True)\ndef g(x):\n    return x + 1.0\n",
    )
    a = _write(
        tmp_path / f"nc_a_{tag}.py",
        f"from numba import njit\nfrom nc_b_{tag} import g\n\n"
        "@njit(cache=True)\ndef f(x):\n    return 2.0 * g(x)\n",
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    mod_a = importlib.import_module(f"nc_a_{tag}")
    assert mod_a.f(1.0) == 4.0  # compiled and cached
    deps = {f"nc_a_{tag}": (f"nc_b_{tag}",)}
    assert drop_stale_caches(deps) == 0  # cache newer than both sources
    # b edited after f was cached: f's cache index now older than b
    index = mod_a.f._cache._cache_file._index_path
    past = time.time() - 100.0
    os.utime(index, (past, past))
    os.utime(a, (past - 50.0, past - 50.0))  # f's own file older than its cache
    assert drop_stale_caches({f"nc_a_{tag}": ()}) == 0
    os.utime(b, (past + 50.0, past + 50.0))
    assert drop_stale_caches({f"nc_a_{tag}": ()}) == 0  # numba's own rule misses the edit
    assert drop_stale_caches(deps) == 1
    assert drop_stale_caches(deps) == 0  # flushed: the index is new again


def test_turbine_models_check_their_caches_once_per_process():
    GasTurbinePlant()  # make_params checks the model's caches
    assert "plant.gasturbine.model" in tc._caches_checked
    assert tc.refresh_caches("plant.gasturbine.model") == 0
