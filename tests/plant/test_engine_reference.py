"""hd-12.7 reproduction: the numba kernel against an independent plain-numpy/scipy model.

The reference below is written again from the equations of Wahlström & Eriksson (2011) as
listed in the reference document (not imported from the kernel) with the published hd-12.7
values, and integrated with scipy's stiff solvers at tight tolerances.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant.models import engine as E
from plant.models.airpath import init_state
from plant.models.steady import steady_state

HD = dict(
    Vd=0.0127,
    ncyl=6,
    rc=17.0,
    Vim=0.0220,
    Vem=0.0200,
    Ra=287.0,
    Re=286.0,
    cpa=1011.0,
    cpe=1332.0,
    cva=724.0,
    ga=1.3964,
    ge=1.2734,
    gc=1.35,
    Tamb=298.4636,
    pamb=1.0111e5,
    Tim=300.6186,
    qHV=42.9e6,
    AFs=14.57,
    XOc=0.2314,
    Tw=298.4636,
    dpipe=0.1,
    lpipe=1.0,
    npipe=2,
    htot=96.2755,
    cvol=(-2.08166198432250e-4, -3.44651580527006e-3, 1.14970210210591),
    eta_sc=1.1015,
    xcv=2.3371e-14,
    eta_igch=0.6894,
    cfr=(0.972722756898463, -0.676883030256722, 0.598189125972120),
    Aegr=4.0e-4,
    Pi_egropt=0.65,
    cegr=(-1.11042379923460e-4, 1.77806122860778e-2, 0.0),
    tau_degr=0.065,
    tau_egr1=0.05,
    tau_egr2=0.13,
    Kegr=1.8,
    Avgt=8.4558e-4,
    Rt=0.04,
    Kt=2.8902,
    cf1=1.948,
    cf2=-0.7763,
    cvgt1=126.8719,
    cvgt2=117.1447,
    BSRopt=0.9755,
    eta_tmmax=0.818,
    cm=(1.3563, 2769.2, 0.01),
    wtlin=2796.9,
    cmlin=1.4021,
    tau_vgt=0.025,
    tau_dvgt=0.04,
    Jt=2.0e-4,
    Rc=0.04,
    cwpsi=(1.0882e-8, -1.7320e-4, 1.0286),
    cwphi=(-1.4298e-8, -0.0015, 29.6462),
    cPsi2=0.0,
    cPhi2=0.0,
    eta_cmax=0.7364,
    Wcopt=0.2753,
    picopt=1.0455,
    cpi=0.2708,
    Qc=np.array([[3.09189776853185, -2.48232013831700], [-2.48232013831700, 2.14785596204381]]),
)


def ref_flows(z, n, ud, uegr_act, uvgt_act, P=HD):
    """Flows and powers of the published model (plain python), all its saturations."""
    pim, pem, xoim, _xoem, wt = z
    wt = max(wt, 100.0)
    eta_vol = P["cvol"][0] * math.sqrt(pim) + P["cvol"][1] * math.sqrt(n) + P["cvol"][2]
    Wei = eta_vol * pim * n * P["Vd"] / (120 * P["Ra"] * P["Tim"])
    Wf = 1e-6 * ud * n * P["ncyl"] / 120
    Weo = Wei + Wf
    # exhaust temperature: Seliger cycle fixed point
    ga, rc = P["ga"], P["rc"]
    Pie = pem / pim
    xr, T1 = 0.0, P["Tim"]
    for _ in range(100):
        T1_old = T1
        qin = Wf * P["qHV"] / (Wf + Wei) * (1 - xr)
        xp = 1 + qin * P["xcv"] / (P["cva"] * T1 * rc ** (ga - 1))
        xv = 1 + qin * (1 - P["xcv"]) / (
            P["cpa"] * (qin * P["xcv"] / P["cva"] + T1 * rc ** (ga - 1))
        )
        Te = (
            P["eta_sc"]
            * Pie ** (1 - 1 / ga)
            * rc ** (1 - ga)
            * xp ** (1 / ga - 1)
            * (qin * ((1 - P["xcv"]) / P["cpa"] + P["xcv"] / P["cva"]) + T1 * rc ** (ga - 1))
        )
        Te = min(Te, 1500.0)
        xr = min(max(Pie ** (1 / ga) * xp ** (-1 / ga) / (rc * xv), 0.0), 1.0)
        T1 = max(xr * Te + (1 - xr) * P["Tim"], 273.0)
        if abs(T1 - T1_old) < 1e-11 * T1:
            break
    Tem = P["Tw"] + (Te - P["Tw"]) * math.exp(
        -P["htot"] * math.pi * P["dpipe"] * P["lpipe"] * P["npipe"] / (Weo * P["cpe"])
    )
    # EGR valve
    ue = min(max(uegr_act, 0.0), 100.0)
    c1, c2, c3 = P["cegr"]
    fegr = c1 * ue**2 + c2 * ue + c3 if ue <= -c2 / (2 * c1) else c3 - c2**2 / (4 * c1)
    fegr = min(max(fegr, 0.0), 1.0)
    Piegr = min(max(pim / pem, P["Pi_egropt"]), 1.0)
    Psiegr = 1 - ((1 - Piegr) / (1 - P["Pi_egropt"]) - 1) ** 2
    Wegr = P["Aegr"] * fegr * pem * Psiegr / math.sqrt(Tem * P["Re"]) if pim < pem else 0.0
    # turbine
    uv = min(max(uvgt_act, 20.0), 100.0)
    Pit = min(P["pamb"] / pem, 0.9999)
    fvgt = P["cf2"] + P["cf1"] * math.sqrt(max(0.0, 1 - ((uv - P["cvgt2"]) / P["cvgt1"]) ** 2))
    Wt = P["Avgt"] * pem * math.sqrt(1 - Pit ** P["Kt"]) * fvgt / math.sqrt(Tem * P["Re"])
    dht = P["cpe"] * Tem * (1 - Pit ** (1 - 1 / P["ge"]))
    BSR = P["Rt"] * wt / math.sqrt(2 * dht)
    if wt >= P["wtlin"]:
        cm = P["cm"][0] * (wt - P["cm"][1]) ** P["cm"][2]
    else:
        cm = P["cmlin"] * max(0.0, wt - P["cm"][1]) / (P["wtlin"] - P["cm"][1])
    eta_tm = min(max(P["eta_tmmax"] - cm * (BSR - P["BSRopt"]) ** 2, 0.2), P["eta_tmmax"])
    Pt = eta_tm * Wt * dht
    # compressor
    Pic = max(pim / P["pamb"], 1.0)
    Psic = 2 * P["cpa"] * P["Tamb"] * (Pic ** (1 - 1 / ga) - 1) / (P["Rc"] ** 2 * wt**2)
    cPsi1 = np.polyval(P["cwpsi"], wt)
    cPhi1 = max(np.polyval(P["cwphi"], wt), 1e-3)
    Phic = math.sqrt(max(0.0, (1 - cPsi1 * (Psic - P["cPsi2"]) ** 2) / cPhi1)) + P["cPhi2"]
    Wc = P["pamb"] * math.pi * P["Rc"] ** 3 * wt * Phic / (P["Ra"] * P["Tamb"])
    chi = np.array([Wc - P["Wcopt"], (Pic - 1) ** P["cpi"] - P["picopt"]])
    eta_c = min(max(P["eta_cmax"] - chi @ P["Qc"] @ chi, 0.2), P["eta_cmax"])
    Pc = Wc * P["cpa"] * P["Tamb"] * (Pic ** (1 - 1 / ga) - 1) / eta_c
    XOe = (Wei * xoim - Wf * P["AFs"] * P["XOc"]) / Weo
    Wig = P["eta_igch"] * (1 - rc ** (1 - P["gc"])) * ud * 1e-6 * P["qHV"] * P["ncyl"]
    N = n / 1000
    Me = (Wig - P["Vd"] * (pem - pim) - P["Vd"] * 1e5 * np.polyval(P["cfr"], N)) / (4 * math.pi)
    return dict(Wc=Wc, Wegr=Wegr, Wei=Wei, Weo=Weo, Wt=Wt, Tem=Tem, Pt=Pt, Pc=Pc, XOe=XOe, Me=Me)


def ref_rhs(t, s, n, ud, egr_cmd, vgt_cmd, P=HD):
    """8-state right-hand side; ``egr_cmd(t)``/``vgt_cmd(t)`` are the delayed commands."""
    pim, pem, xoim, xoem, wt, ue1, ue2, uv = s
    ue = P["Kegr"] * ue1 - (P["Kegr"] - 1) * ue2
    f = ref_flows((pim, pem, xoim, xoem, wt), n, ud, ue, uv, P)
    kim = P["Ra"] * P["Tim"] / P["Vim"]
    kem = P["Re"] * f["Tem"] / P["Vem"]
    ein = egr_cmd(t - P["tau_degr"])
    vin = vgt_cmd(t - P["tau_dvgt"])
    return [
        kim * (f["Wc"] + f["Wegr"] - f["Wei"]),
        kem * (f["Weo"] - f["Wt"] - f["Wegr"]),
        kim / pim * ((xoem - xoim) * f["Wegr"] + (P["XOc"] - xoim) * f["Wc"]),
        kem / pem * (f["XOe"] - xoem) * f["Weo"],
        (f["Pt"] - f["Pc"]) / (P["Jt"] * max(wt, 100.0)),
        (ein - ue1) / P["tau_egr1"],
        (ein - ue2) / P["tau_egr2"],
        (vin - uv) / P["tau_vgt"],
    ]


def _kernel_start(n, fuel, egr, vgt):
    p = E.preset("hd-12.7")
    x = init_state(p, n, fuel, egr, vgt)
    u = np.array([fuel, p[E.PARAM_INDEX["soi_nom"]], p[E.PARAM_INDEX["rail_nom"]], egr, vgt])
    return p, x, u


POINTS = [
    (1500.0, 100.0, 0.0, 60.0),
    (1200.0, 150.0, 30.0, 40.0),
    (1800.0, 200.0, 10.0, 80.0),
    (1000.0, 60.0, 50.0, 50.0),
]


@pytest.mark.parametrize(("n", "fuel", "egr", "vgt"), POINTS)
def test_steady_state_matches_independent_integration(n, fuel, egr, vgt):
    _p, x, _u = _kernel_start(n, fuel, egr, vgt)
    # independent: integrate the reference from the authors' initial state to equilibrium
    s0 = [HD["pamb"], HD["pamb"], HD["XOc"], HD["XOc"], 5236.0, egr, egr, vgt]
    sol = solve_ivp(
        ref_rhs,
        (0.0, 40.0),
        s0,
        method="LSODA",
        rtol=1e-9,
        atol=1e-9,
        args=(n, fuel, lambda t: egr, lambda t: vgt),
    )
    ref = sol.y[:, -1]
    assert sol.success
    np.testing.assert_allclose(x[:5], ref[:5], rtol=2e-5)
    # the public steady_state at nominal timing/rail gives the published torque
    r = steady_state(
        "hd-12.7", speed_rpm=n, fuel_mg=fuel, soi_deg=4.0, rail_bar=1500.0, egr_pct=egr, vgt_pct=vgt
    )
    f = ref_flows(ref[:5], n, fuel, egr, vgt)
    assert r["torque_nm"] == pytest.approx(f["Me"], rel=2e-5)
    assert r["p_boost_bar"] == pytest.approx(ref[0] * 1e-5, rel=2e-5)
    assert r["turbo_krpm"] == pytest.approx(ref[4] * 30 / math.pi * 1e-3, rel=2e-5)
    assert r["t_exh_c"] == pytest.approx(f["Tem"] - 273.15, rel=1e-4)


def _step_compare(n, fuel, egr0, vgt0, egr1, vgt1, t_step=0.1, t_end=2.0):
    p, x, u = _kernel_start(n, fuel, egr0, vgt0)
    s0 = x[:8].copy()
    y = np.empty(E.N_Y)
    dt = 1e-3
    k_step = round(t_step / dt)
    times = np.arange(1, round(t_end / dt) + 1) * dt
    kern = np.empty((times.size, 5))
    for k in range(times.size):
        if k == k_step:
            u[E.U_EGR], u[E.U_VGT] = egr1, vgt1
        E.engine_step(x, u, n, p, dt, 0, y)
        kern[k] = x[:5]

    def egr_cmd(t):
        return egr1 if t >= t_step - 1e-12 else egr0

    def vgt_cmd(t):
        return vgt1 if t >= t_step - 1e-12 else vgt0

    # integrate piecewise between the input discontinuities (delayed switch times, all on
    # the 1 ms grid so each piece ends on an output time)
    breaks = sorted({0.0, t_step + HD["tau_dvgt"], t_step + HD["tau_degr"], t_end})
    ys = []
    s = s0
    for a, b in itertools.pairwise(breaks):
        te = times[(times > a + 1e-9) & (times <= b + 1e-9)]
        sol = solve_ivp(
            ref_rhs,
            (a, te[-1]),
            s,
            method="Radau",
            rtol=1e-10,
            atol=1e-8,
            t_eval=te,
            args=(n, fuel, egr_cmd, vgt_cmd),
        )
        assert sol.success
        ys.append(sol.y)
        s = sol.y[:, -1]
    ref = np.hstack(ys).T[:, :5]
    return times, kern, ref


@pytest.mark.parametrize(
    ("n", "fuel", "egr0", "vgt0", "egr1", "vgt1"),
    [
        (1500.0, 120.0, 20.0, 60.0, 20.0, 40.0),  # VGT closing step
        (1200.0, 150.0, 10.0, 50.0, 40.0, 50.0),  # EGR opening step
    ],
)
def test_euler_1ms_tracks_stiff_reference_after_steps(n, fuel, egr0, vgt0, egr1, vgt1):
    _times, kern, ref = _step_compare(n, fuel, egr0, vgt0, egr1, vgt1, t_end=1.5)
    assert ref.shape == kern.shape
    rel = np.abs(kern - ref) / np.abs(ref)
    assert rel[:, [0, 1, 4]].max() < 1e-3  # p_im, p_em, w_t
    assert np.abs(kern[:, 2:4] - ref[:, 2:4]).max() < 1e-3 * HD["XOc"]
    # and the response is not trivial: the step really moved the states
    moved = np.abs(ref[-1, :3] - ref[0, :3]) / np.abs(ref[0, :3])
    assert moved.max() > 5e-3


def test_rk4_closer_than_euler():
    p, x_e, u = _kernel_start(1500.0, 120.0, 20.0, 60.0)
    x_r = x_e.copy()
    u[E.U_VGT] = 35.0
    y = np.empty(E.N_Y)
    for _ in range(300):
        E.engine_step(x_e, u, 1500.0, p, 1e-3, 0, y)
        E.engine_step(x_r, u, 1500.0, p, 1e-3, 1, y)
    x_f, _ = x_e.copy(), None
    p2, x_f, u2 = _kernel_start(1500.0, 120.0, 20.0, 60.0)
    u2[E.U_VGT] = 35.0
    for _ in range(3000):  # fine Euler as the reference (dead times are multiples of 1 ms)
        E.engine_step(x_f, u2, 1500.0, p2, 1e-4, 0, y)
    err_e = abs(x_e[E.X_PEM] - x_f[E.X_PEM])
    err_r = abs(x_r[E.X_PEM] - x_f[E.X_PEM])
    assert err_r < err_e


def test_vgt_step_boost_is_non_minimum_phase():
    """Closing the VGT: boost first dips, then rises well above the start (published)."""
    p, x, u = _kernel_start(1500.0, 150.0, 0.0, 60.0)
    y = np.empty(E.N_Y)
    E.engine_outputs(x, u, 1500.0, p, y)
    pb0 = y[E.Y_P_BOOST_TRUE_BAR]
    u[E.U_VGT] = 40.0
    trace = []
    for _ in range(5000):
        E.engine_step(x, u, 1500.0, p, 1e-3, 0, y)
        trace.append(y[E.Y_P_BOOST_TRUE_BAR] - pb0)
    trace = np.array(trace)
    k_min = int(trace.argmin())
    assert trace[k_min] < -5e-3  # initial dip
    assert 40 < k_min < 1000  # after the 40 ms dead time, early
    assert trace[-1] > 0.3  # then a large rise


def test_egr_step_lowers_compressor_flow_and_intake_oxygen():
    p, x, u = _kernel_start(1500.0, 100.0, 20.0, 50.0)
    y = np.empty(E.N_Y)
    E.engine_outputs(x, u, 1500.0, p, y)
    wc0, xo0 = y[E.Y_W_C_KG_S], y[E.Y_X_O_IM]
    u[E.U_EGR] = 40.0
    for _ in range(10000):
        E.engine_step(x, u, 1500.0, p, 1e-3, 0, y)
    assert y[E.Y_W_C_KG_S] < wc0 - 5e-3
    assert y[E.Y_X_O_IM] < xo0 - 1e-3


def _wc_after_vgt_step(n, fuel, egr, vgt, dv):
    p, x, u = _kernel_start(n, fuel, egr, vgt)
    y = np.empty(E.N_Y)
    E.engine_outputs(x, u, n, p, y)
    w0 = y[E.Y_W_C_KG_S]
    u[E.U_VGT] = vgt + dv
    for _ in range(15000):
        E.engine_step(x, u, n, p, 1e-3, 0, y)
    return y[E.Y_W_C_KG_S] - w0


def test_vgt_to_compressor_flow_gain_changes_sign_with_egr():
    """Published behaviour: the sign of u_vgt -> W_c depends on the operating point. Opening
    the VGT lowers the compressor flow without EGR but raises it with a lot of EGR (less
    back-pressure, less EGR, more fresh air)."""
    assert _wc_after_vgt_step(1500.0, 120.0, 0.0, 30.0, 5.0) < -5e-3
    assert _wc_after_vgt_step(1500.0, 120.0, 60.0, 30.0, 5.0) > 5e-3
    assert _wc_after_vgt_step(1500.0, 200.0, 60.0, 30.0, 5.0) > 5e-3
    assert _wc_after_vgt_step(1500.0, 200.0, 60.0, 70.0, 5.0) < -5e-3


@pytest.mark.parametrize(("n", "fuel", "egr", "vgt"), POINTS)
def test_nominal_torque_and_air_path_equal_the_published_model(n, fuel, egr, vgt):
    """At nominal timing and rail the equilibrium (solved independently with scipy's fsolve
    on the reference equations) and its torque agree to solver precision."""
    from scipy.optimize import fsolve

    def resid(z):
        s = [z[0] * 1e5, z[1] * 1e5, HD["XOc"], HD["XOc"], z[2] * 1e4, egr, egr, vgt]
        d = ref_rhs(0.0, s, n, fuel, lambda t: egr, lambda t: vgt)
        return [d[0] / 1e5, d[1] / 1e5, d[4] / 1e4]

    r = steady_state(
        "hd-12.7", speed_rpm=n, fuel_mg=fuel, soi_deg=4.0, rail_bar=1500.0, egr_pct=egr, vgt_pct=vgt
    )
    z0 = [r["p_boost_bar"], r["p_exh_bar"], r["turbo_krpm"] * 1e3 * math.pi / 30 / 1e4]
    z = fsolve(resid, [v * 1.01 for v in z0], xtol=1e-13)
    assert np.max(np.abs(resid(z))) < 1e-9
    np.testing.assert_allclose(z0, z, rtol=1e-8)
    f = ref_flows((z[0] * 1e5, z[1] * 1e5, HD["XOc"], HD["XOc"], z[2] * 1e4), n, fuel, egr, vgt)
    assert r["torque_nm"] == pytest.approx(f["Me"], rel=1e-8)
