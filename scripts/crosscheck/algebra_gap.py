"""Gap acceleration under the CNFTSMC with i_q = i_q* and exact measurements (brief E, algebra part)."""
import sympy as sp
J, B, Js, Bs, eta, kT, Kt, h = sp.symbols('J B J_s B_s eta k_T K_t h', positive=True)
w, ws, dth, rdd, thsw, iqsw, a = sp.symbols('omega omega_s Delta_theta thdd_s_star theta_sw i_qsw a')
TL = sp.Function('T_L')(dth)                  # true gear torque (dead zone), motor side
tau = sp.Function('tau')(dth)
Tf = kT*dth + kT/(2*h)*tau                    # controller's smooth model at the (exactly measured) gap
E = sp.Symbol('E')                             # E = T_L - T_f  (|E| < k_T ln2/(2h))

def gap_acc(thdd_star):
    iq = J/Kt*((Tf + B*w)/J + thdd_star + iqsw)        # i_q = i_q*
    thdd = (Kt*iq - B*w - TL)/J                          # motor, eq.(1)
    thsdd = (eta*TL - Bs*ws)/Js                          # flap, eq.(2)
    return sp.simplify(sp.expand((thdd - eta*thsdd).subs(TL, Tf + E)))

as_hat = (eta*Tf - Bs*ws)/Js
g_model = gap_acc(eta*as_hat + a)
g_design = gap_acc(eta*(rdd + thsw) + a)
print("model  : d2(gap)/dt2 =", sp.collect(sp.expand(g_model), E))
print("   d/dk_T :", sp.simplify(sp.diff(g_model, kT)))
print("design : d2(gap)/dt2 =", sp.collect(sp.expand(g_design), [E, dth, tau]))
print("   d/dk_T :", sp.simplify(sp.diff(g_design, kT)))
# design, rewritten with the gap error e3 = dth - dth*, dth* = T*/kT - tau/(2h) (tau taken at the measured gap,
# i.e. the same tau as in T_f), T* = (Bs ws + Js(rdd+thsw))/eta
T = sp.Symbol('tau_m')
g_d = g_design.subs(tau, T)
Tstar = (Bs*ws + Js*(rdd + thsw))/eta
e3 = sp.Symbol('e_3')
g_d_e3 = sp.simplify(g_d.subs(dth, e3 + Tstar/kT - T/(2*h)))
print("design, with dth = e3 + dth*:", sp.collect(sp.expand(g_d_e3), [E, e3]))
print("   Tf(dth) - T* =", sp.simplify((kT*dth + kT/(2*h)*T).subs(dth, e3 + Tstar/kT - T/(2*h)) - Tstar))
