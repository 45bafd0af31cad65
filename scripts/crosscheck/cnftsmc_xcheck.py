#!/usr/bin/env python3
"""Independent cross-check of the CNFTSMC (issue 9), written from the paper + PAPER_NOTES + brief E only.

Plant  : PMSM eq.(1) (Ld=Lq), flap eq.(2), gear eq.(3) with the TRUE dead zone, no load torque.
         RK4 at DT (default 10 us).
Current: PI on i_d (i_d*=0) and i_q at 10 kHz, kp=43.98 V/A, ki=10870 V/(A s), dq decoupling,
         one-period computation delay, |u_dq| <= 270/sqrt(3) (circular), conditional-integration anti-windup.
Sensors: motor encoder 16384 cpr, flap encoder 2^17 cpr (floor quantisation), speeds = backward
         difference at 5 kHz through a first-order 800 Hz low-pass (exact discretisation).
Control: CNFTSMC eqs.(8)-(14) with PAPER_NOTES 5-9, 5 kHz, see brief E.
  scheme 0 "design": sigma1_dot = e2 + l1*th_sw,  thdd* = eta*(thsdd* + th_sw) + a_TD
  scheme 1 "model" : sigma1_dot = e2 + l1*(a_s_hat - thsdd*), thdd* = eta*a_s_hat + a_TD
  (sigma2_dot = e4 + l2*iq_sw in both)
Filter discretisation (Remark 7 low-pass) option hold:
  0 = ZOH of v_k
  1 = FOH, ramp v_{k-1} -> v_k over [t_k, t_k+T] (causal, "delayed" triangle hold)   [default]
  2 = predictive FOH, ramp from v_k with slope (v_k - v_{k-1})/T
"""
import sys
import time
import numpy as np
from numba import njit

# ---------------- parameters ----------------
L = 7e-3; R = 1.73; P = 5.0; PHI = 0.143; J = 2.8e-4; B = 1e-4
JS = 0.4; BS = 0.12; ETA = 30.0; KT = 160.0; ALPHA = 0.02
KTQ = 1.5 * P * PHI            # torque constant 1.0725 N m/A
UMAX = 270.0 / np.sqrt(3.0)
KP_I = 43.98; KI_I = 10870.0
H = 200.0
LAM1 = 0.1; LAM2 = 0.1
B11 = 10.0; B21 = 10.0; B12 = 0.4; B22 = 0.4
G11 = 2.0; G21 = 2.0; G12 = 1.5; G22 = 1.5
K1S = 120.0; K2S = 400.0; K1 = 20.0; K2 = 35.0
THSW_MAX = 640.0; IQSW_MAX = 5e4
IQ_MAX = 13.0
W_TD = 500.0
F_LP = 800.0
Q_M = 2 * np.pi / 16384.0
Q_S = 2 * np.pi / 2.0**17
TS = 1.0 / 5000.0   # controller period
TC = 1.0 / 10000.0  # current loop period


@njit(cache=True)
def lncosh(y):
    ay = abs(y)
    return ay + np.log1p(np.exp(-2.0 * ay)) - np.log(2.0)


@njit(cache=True)
def tau(x):
    return lncosh(H * (x - ALPHA)) - lncosh(H * (x + ALPHA))


@njit(cache=True)
def Tf(x):
    return KT * x + KT / (2.0 * H) * tau(x)


@njit(cache=True)
def TL_true(x):
    if x > ALPHA:
        return KT * (x - ALPHA)
    elif x < -ALPHA:
        return KT * (x + ALPHA)
    return 0.0


@njit(cache=True)
def sig(x, a):
    if x == 0.0:
        return 0.0
    return np.sign(x) * abs(x) ** a


@njit(cache=True)
def deriv(x, ud, uq, out, smooth):
    ths, ws, th, w, i_d, i_q = x[0], x[1], x[2], x[3], x[4], x[5]
    TLg = Tf(th - ETA * ths) if smooth else TL_true(th - ETA * ths)
    out[0] = ws
    out[1] = (ETA * TLg - BS * ws) / JS
    out[2] = w
    out[3] = (KTQ * i_q - B * w - TLg) / J
    out[4] = (ud - R * i_d + P * w * L * i_q) / L
    out[5] = (uq - R * i_q - P * w * L * i_d - P * PHI * w) / L


@njit(cache=True)
def rk4(x, ud, uq, dt, k1, k2, k3, k4, xt, smooth):
    deriv(x, ud, uq, k1, smooth)
    for i in range(6):
        xt[i] = x[i] + 0.5 * dt * k1[i]
    deriv(xt, ud, uq, k2, smooth)
    for i in range(6):
        xt[i] = x[i] + 0.5 * dt * k2[i]
    deriv(xt, ud, uq, k3, smooth)
    for i in range(6):
        xt[i] = x[i] + dt * k3[i]
    deriv(xt, ud, uq, k4, smooth)
    for i in range(6):
        x[i] += dt / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])


@njit(cache=True)
def filt_adv(x, v_prev, v_now, phi, lam, T, hold):
    # exact step of x + lam*xdot = v over one period T
    if hold == 0:
        return phi * x + (1 - phi) * v_now
    ramp = 1.0 - lam / T * (1.0 - phi)   # response at T to a unit ramp t/T
    if hold == 1:
        return phi * x + (1 - phi) * v_prev + ramp * (v_now - v_prev)
    return phi * x + (1 - phi) * v_now + ramp * (v_now - v_prev)


@njit(cache=True)
def simulate(scheme, ref, amp, freq, tend, sub_c, hold, td_first, quant, smooth=False, w_td=W_TD, gapinv=False, offm=-1.0, offs=-1.0):
    """sub_c: plant steps per current-loop period (10 -> 10 us). ref 0 step amp, 1 sinusoid amp*sin(2 pi f t)"""
    dt = TC / sub_c
    ncur = int(round(tend / TC))
    nlog = ncur // 2 + 1
    log = np.zeros((nlog, 16))
    x = np.zeros(6)
    k1 = np.zeros(6); k2 = np.zeros(6); k3 = np.zeros(6); k4 = np.zeros(6); xt = np.zeros(6)
    # current loop
    Id = 0.0; Iq = 0.0; ud_app = 0.0; uq_app = 0.0
    # sensors
    thm_prev = 0.0; thsm_prev = 0.0; w_hat = 0.0; ws_hat = 0.0
    c_lp = 1.0 - np.exp(-2 * np.pi * F_LP * TS)
    # controller states
    th_sw = 0.0; iq_sw = 0.0; v1_prev = 0.0; v2_prev = 0.0
    phi1 = np.exp(-TS / LAM1); phi2 = np.exp(-TS / LAM2)
    tdx = 0.0; tdv = 0.0; tda = 0.0; td_init = False
    iq_ref = 0.0
    # metrics
    peak_iq = 0.0
    side = 0; crossings = 0
    t_last = tend - 0.5
    ilog = 0
    for kc in range(ncur):
        t = kc * TC
        if kc % 2 == 0:
            # ---------- 5 kHz controller ----------
            # quant bitmask: 1 motor encoder, 2 flap encoder, 4 round instead of floor
            thm = x[2]; thsm = x[0]
            off = 0.5 if (quant & 4) else 0.0
            om = off if offm < 0 else offm    # encoder zero phase, in LSB
            os_ = off if offs < 0 else offs
            if quant & 1:
                thm = np.floor(x[2] / Q_M + om) * Q_M
            if quant & 2:
                thsm = np.floor(x[0] / Q_S + os_) * Q_S
            if kc > 0:
                w_hat += c_lp * ((thm - thm_prev) / TS - w_hat)
                ws_hat += c_lp * ((thsm - thsm_prev) / TS - ws_hat)
            thm_prev = thm; thsm_prev = thsm
            # reference
            if ref == 0:
                r = amp; rd = 0.0; rdd = 0.0
            else:
                wr = 2 * np.pi * freq
                r = amp * np.sin(wr * t); rd = amp * wr * np.cos(wr * t); rdd = -amp * wr * wr * np.sin(wr * t)
            dth_m = thm - ETA * thsm
            Tfm = Tf(dth_m)
            a_s_hat = (ETA * Tfm - BS * ws_hat) / JS
            # stage 1
            e1 = thsm - r
            e2 = ws_hat - rd
            sg1 = e1 + LAM1 * e2
            if scheme == 0:
                sg1d = e2 + LAM1 * th_sw
            else:
                sg1d = e2 + LAM1 * (a_s_hat - rdd)
            s1 = sg1 + B11 * sig(sg1, G11) + B12 * sig(sg1d, G12)
            v1 = -(sig(sg1d, 2 - G12) / (B12 * G12) * (1 + B11 * G11 * abs(sg1) ** (G11 - 1))
                   + K1S * s1 + K1 * np.sign(s1))
            Tstar = (BS * ws_hat + JS * (rdd + th_sw)) / ETA
            if gapinv:   # diagnostic only (PAPER_NOTES 12): dth* = Tf^-1(T*), Newton
                xg = Tstar / KT
                for it in range(60):
                    fp = KT + 0.5 * KT * (np.tanh(H * (xg - ALPHA)) - np.tanh(H * (xg + ALPHA)))
                    xg -= (Tf(xg) - Tstar) / max(fp, 1e-3)
                dth_star = xg
            else:
                dth_star = Tstar / KT - tau(dth_m) / (2 * H)
            th_star = ETA * thsm + dth_star
            # tracking differentiator on the gap demand
            if not td_init:
                tdx = dth_star; tdv = 0.0; tda = 0.0; td_init = True
            if td_first:
                tda += TS * (w_td ** 3 * (dth_star - tdx) - 3 * w_td ** 2 * tdv - 3 * w_td * tda)
                tdv += TS * tda
                tdx += TS * tdv
            thd_star = ETA * ws_hat + tdv
            if scheme == 0:
                thdd_star = ETA * (rdd + th_sw) + tda
            else:
                thdd_star = ETA * a_s_hat + tda
            if not td_first:
                tda += TS * (w_td ** 3 * (dth_star - tdx) - 3 * w_td ** 2 * tdv - 3 * w_td * tda)
                tdv += TS * tda
                tdx += TS * tdv
            # stage 2
            e3 = thm - th_star
            e4 = w_hat - thd_star
            sg2 = e3 + LAM2 * e4
            sg2d = e4 + LAM2 * iq_sw
            s2 = sg2 + B21 * sig(sg2, G21) + B22 * sig(sg2d, G22)
            v2 = -(sig(sg2d, 2 - G22) / (B22 * G22) * (1 + B21 * G21 * abs(sg2) ** (G21 - 1))
                   + K2S * s2 + K2 * np.sign(s2))
            iqeq = (Tfm + B * w_hat) / J + thdd_star
            iq_ref = J / KTQ * (iqeq + iq_sw)
            iq_unc = iq_ref
            if iq_ref > IQ_MAX:
                iq_ref = IQ_MAX
            elif iq_ref < -IQ_MAX:
                iq_ref = -IQ_MAX
            # log
            log[ilog, 0] = t; log[ilog, 1] = x[0]; log[ilog, 2] = x[2]; log[ilog, 3] = x[1]
            log[ilog, 4] = x[3]; log[ilog, 5] = x[5]; log[ilog, 6] = iq_ref; log[ilog, 7] = th_sw
            log[ilog, 8] = iq_sw; log[ilog, 9] = x[2] - ETA * x[0]; log[ilog, 10] = dth_star
            log[ilog, 11] = s1; log[ilog, 12] = s2; log[ilog, 13] = r; log[ilog, 14] = ws_hat; log[ilog, 15] = w_hat
            ilog += 1
            # filters advance (after use this sample)
            th_sw = filt_adv(th_sw, v1_prev, v1, phi1, LAM1, TS, hold)
            iq_sw = filt_adv(iq_sw, v2_prev, v2, phi2, LAM2, TS, hold)
            v1_prev = v1; v2_prev = v2
            th_sw = min(max(th_sw, -THSW_MAX), THSW_MAX)
            iq_sw = min(max(iq_sw, -IQSW_MAX), IQSW_MAX)
        # ---------- 10 kHz current loop ----------
        ud_new_e = 0.0 - x[4]
        uq_new_e = iq_ref - x[5]
        Id_try = Id + KI_I * TC * ud_new_e
        Iq_try = Iq + KI_I * TC * uq_new_e
        ud_c = KP_I * ud_new_e + Id_try - P * w_hat * L * x[5]
        uq_c = KP_I * uq_new_e + Iq_try + P * w_hat * (L * x[4] + PHI)
        mag = np.sqrt(ud_c * ud_c + uq_c * uq_c)
        if mag > UMAX:
            ud_c *= UMAX / mag; uq_c *= UMAX / mag      # saturate, do not integrate
        else:
            Id = Id_try; Iq = Iq_try
        # apply the voltage computed LAST period (one-period delay)
        for ks in range(sub_c):
            rk4(x, ud_app, uq_app, dt, k1, k2, k3, k4, xt, smooth)
            if abs(x[5]) > peak_iq:
                peak_iq = abs(x[5])
            tt = t + (ks + 1) * dt
            dth = x[2] - ETA * x[0]
            ns = side
            if dth > ALPHA:
                ns = 1
            elif dth < -ALPHA:
                ns = -1
            if ns != side:
                if side != 0 and tt > t_last:
                    crossings += 1
                side = ns
        ud_app = ud_c; uq_app = uq_c
    return log[:ilog], peak_iq, crossings


def step_metrics(log, peak_iq, crossings, amp=1.0, tend=2.0):
    t = log[:, 0]; y = log[:, 1]
    def cross(level):
        idx = np.argmax(y >= level)
        if y[idx] < level:
            return np.nan
        if idx == 0:
            return t[0]
        return t[idx - 1] + (level - y[idx - 1]) / (y[idx] - y[idx - 1]) * (t[idx] - t[idx - 1])
    tr = cross(0.9 * amp) - cross(0.1 * amp)
    os_ = (y.max() - amp) / amp * 100
    m = t >= tend - 0.5
    return dict(rise_ms=tr * 1e3, overshoot_pct=os_, mean_err_last=np.mean(y[m] - amp),
                half_pp_last=0.5 * (y[m].max() - y[m].min()), gap_cross_per_s=crossings / 0.5,
                peak_iq=peak_iq, peak_iqref=np.abs(log[:, 6]).max(),
                thsw_sat_frac=np.mean(np.abs(log[:, 7]) >= THSW_MAX * 0.999),
                iq_sat_frac=np.mean(np.abs(log[:, 6]) >= IQ_MAX * 0.999))


def sine_fit(log, amp, freq, t0=0.5):
    t = log[:, 0]; y = log[:, 1]
    m = t >= t0
    w = 2 * np.pi * freq
    A = np.column_stack([np.sin(w * t[m]), np.cos(w * t[m]), np.ones(m.sum())])
    c, *_ = np.linalg.lstsq(A, y[m], rcond=None)
    gain = np.hypot(c[0], c[1]) / amp
    phase = np.degrees(np.arctan2(c[1], c[0]))   # y ~ G sin(wt + phase)
    resid = y[m] - A @ c
    err = y[m] - log[m, 13]
    return dict(gain=gain, phase_lag_deg=-phase, offset=c[2], resid_rms=np.sqrt(np.mean(resid**2)),
                err_rms=np.sqrt(np.mean(err**2)), err_max=np.abs(err).max(), peak_iq_ref=np.abs(log[:, 6]).max())


def fmt(d):
    return ", ".join(f"{k}={v:.5g}" for k, v in d.items())


if __name__ == "__main__":
    sub_c = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    hold = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    td_first = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    quant = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    print(f"dt={TC/sub_c*1e6:.1f} us, hold={hold}, td_first={td_first}, quant={quant}")
    for scheme, name in ((0, "design"), (1, "model")):
        t0 = time.time()
        log, pk, cr = simulate(scheme, 0, 1.0, 0.0, 2.0, sub_c, hold, td_first, quant)
        np.save(f"log_step_{name}_dt{sub_c}_h{hold}_td{td_first}_q{quant}.npy", log)
        print(f"STEP {name:6s}: {fmt(step_metrics(log, pk, cr))}  ({time.time()-t0:.1f}s)")
    log, pk, cr = simulate(0, 1, 0.3, 2.0, 2.0, sub_c, hold, td_first, quant)
    np.save(f"log_sine_design_dt{sub_c}_h{hold}_td{td_first}_q{quant}.npy", log)
    print(f"SINE design: {fmt(sine_fit(log, 0.3, 2.0))}, peak_iq={pk:.4g}, gapcross/s(last0.5)={cr/0.5:.4g}")
