"""The tracking MPC of ``jaxrace.mpc`` in CasADi: the same OCP, multiple shooting, IPOPT or SQP.

Reference for the JAX solver (tests) and a controller for single laps
(``jaxrace.sim.simulate_host``). Decision variables ``X_0..X_N`` (5 each) and
``U_0..U_{N-1}`` (2 each); constraints ``X_0 = x0`` and
``X_{k+1} = RK4(ks, X_k, U_k, dt)`` (the same RK4 step as ``vehicle.ks_step``);
input bounds as variable bounds; the cost term for term as in ``jaxrace.mpc``
(state-bound penalties with ``fmax(0, .)``). Everything that changes between
calls (state, last input, horizon reference, weights, wheelbase and limits) is
a parameter, so one solver is built per (horizon, dt, method). Each call is
warm-started from the previous solution shifted by one step.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from jaxrace.mpc import MPCConfig, MPCWeights, feedforward, horizon_reference, unwrap_heading
from jaxrace.vehicle import VehicleParams

_NW = 8  # the cost weights: MPCWeights' first 8 fields (the disturbance estimate is not the OCP's)


def _ks(x, u, wheelbase):
    return ca.vertcat(x[4] * ca.cos(x[2]), x[4] * ca.sin(x[2]), x[4] * ca.tan(x[3]) / wheelbase,
                      u[1], u[0])


def _rk4(x, u, wheelbase, dt):
    k1 = _ks(x, u, wheelbase)
    k2 = _ks(x + 0.5 * dt * k1, u, wheelbase)
    k3 = _ks(x + 0.5 * dt * k2, u, wheelbase)
    k4 = _ks(x + dt * k3, u, wheelbase)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class CasadiMPC:
    """The OCP of ``jaxrace.mpc`` as a CasADi NLP.

    Args:
      config: horizon and dt (``gn_iters`` is ignored: the NLP is solved to ``tol``).
      weights, vehicle: defaults for ``solve``/``__call__`` (both can be overridden per call).
      method: "ipopt" (interior point, exact Hessian) or "sqp" (sqpmethod with qrqp).
      tol: optimality tolerance; max_iter: iteration cap.
    """

    def __init__(self, config: MPCConfig = MPCConfig(), weights: MPCWeights = MPCWeights(),
                 vehicle: VehicleParams = VehicleParams(), method: str = "ipopt",
                 tol: float = 1e-8, max_iter: int = 200):
        if method not in ("ipopt", "sqp"):
            raise ValueError(f"CasadiMPC: method must be 'ipopt' or 'sqp', got {method!r}")
        self.config, self.weights, self.vehicle, self.method = config, weights, vehicle, method
        n, dt = config.horizon, config.dt
        X = ca.SX.sym("X", 5, n + 1)
        U = ca.SX.sym("U", 2, n)
        x0 = ca.SX.sym("x0", 5)
        up = ca.SX.sym("u_prev", 2)
        pref = ca.SX.sym("pref", 2, n)
        thref = ca.SX.sym("thref", n)
        vref = ca.SX.sym("vref", n)
        w = ca.SX.sym("w", _NW)
        veh = ca.SX.sym("veh", 4)             # wheelbase, delta_max, v_min, v_max
        q_pos, q_head, q_v, r_da, r_ddd, r_a, r_dd, w_bound = [w[i] for i in range(_NW)]
        L, dmax, vmin, vmax = [veh[i] for i in range(4)]
        J = 0
        g = [X[:, 0] - x0]
        for k in range(n):
            g.append(X[:, k + 1] - _rk4(X[:, k], U[:, k], L, dt))
            xk = X[:, k + 1]
            J += q_pos * ((xk[0] - pref[0, k]) ** 2 + (xk[1] - pref[1, k]) ** 2)
            J += q_head * (xk[2] - thref[k]) ** 2 + q_v * (xk[4] - vref[k]) ** 2
            J += w_bound * (ca.fmax(ca.fabs(xk[3]) - dmax, 0) ** 2 + ca.fmax(xk[4] - vmax, 0) ** 2
                            + ca.fmax(vmin - xk[4], 0) ** 2)
            prev = up if k == 0 else U[:, k - 1]
            J += r_da * (U[0, k] - prev[0]) ** 2 + r_ddd * (U[1, k] - prev[1]) ** 2
            J += r_a * U[0, k] ** 2 + r_dd * U[1, k] ** 2
        wvec = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        pvec = ca.vertcat(x0, up, ca.reshape(pref, -1, 1), thref, vref, w, veh)
        nlp = {"x": wvec, "f": J, "g": ca.vertcat(*g), "p": pvec}
        if method == "ipopt":
            opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                    "ipopt.tol": tol, "ipopt.max_iter": max_iter,
                    "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-3}
            self.solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        else:
            opts = {"qpsol": "qrqp", "print_time": False, "print_header": False,
                    "print_iteration": False, "print_status": False, "max_iter": max_iter,
                    "tol_pr": tol, "tol_du": tol,
                    "qpsol_options": {"print_iter": False, "print_header": False,
                                      "error_on_fail": False}}
            self.solver = ca.nlpsol("mpc", "sqpmethod", nlp, opts)
        self.n_g = 5 * (n + 1)
        self._guess = None
        self._lam = None

    def _bounds(self, vehicle: VehicleParams):
        n = self.config.horizon
        free = np.full(5 * (n + 1), np.inf)
        box = np.tile([vehicle.a_max, vehicle.delta_dot_max], n)
        return np.concatenate([-free, -box]), np.concatenate([free, box])

    def solve(self, x0, ref_h, u_prev, U_init=None, weights: MPCWeights | None = None,
              vehicle: VehicleParams | None = None):
        """Solve the OCP from x0 (5,) with horizon reference ref_h (RefPoint of shape (N,)).

        Args:
          u_prev: (2,) input applied last; U_init: (N, 2) initial inputs (default:
            the previous solution shifted, or zeros), states initialised by a rollout.
        Returns:
          (U (N, 2), X (N + 1, 5), cost, success).
        """
        w = weights or self.weights
        veh = vehicle or self.vehicle
        n, dt = self.config.horizon, self.config.dt
        x0 = np.asarray(x0, float)
        th = np.asarray(unwrap_heading(np.asarray(ref_h.heading, float), x0[2]))
        p = np.concatenate([x0, np.asarray(u_prev, float), np.asarray(ref_h.xy, float).T.reshape(-1, order="F"),
                            th, np.asarray(ref_h.speed, float), np.asarray(tuple(w)[:_NW], float),
                            [veh.wheelbase, veh.delta_max, veh.v_min, veh.v_max]])
        lbx, ubx = self._bounds(veh)
        if U_init is not None or self._guess is None:
            U0 = np.zeros((n, 2)) if U_init is None else np.asarray(U_init, float)
            U0 = np.clip(U0, [-veh.a_max, -veh.delta_dot_max], [veh.a_max, veh.delta_dot_max])
            X0 = [x0]
            for k in range(n):
                X0.append(np.asarray(_rk4(ca.DM(X0[-1]), ca.DM(U0[k]), veh.wheelbase, dt)).ravel())
            guess = np.concatenate([np.asarray(X0).reshape(-1), U0.reshape(-1)])
            lam = None
        else:
            guess, lam = self._guess, self._lam
            guess = guess.copy()
            guess[:5] = x0
        args = dict(x0=guess, p=p, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
        if lam is not None:
            args["lam_g0"] = lam
        sol = self.solver(**args)
        z = np.asarray(sol["x"]).ravel()
        X = z[:5 * (n + 1)].reshape(n + 1, 5)
        U = z[5 * (n + 1):].reshape(n, 2)
        # warm start for the next step: shift by one step
        Xs = np.concatenate([X[1:], X[-1:]])
        Us = np.concatenate([U[1:], U[-1:]])
        self._guess = np.concatenate([Xs.reshape(-1), Us.reshape(-1)])
        self._lam = np.asarray(sol["lam_g"]).ravel()
        success = bool(self.solver.stats()["success"])
        return U, X, float(sol["f"]), success

    def reset(self):
        """Forget the warm start."""
        self._guess = None
        self._lam = None

    def __call__(self, x, ref, t, u_prev):
        """Policy for ``sim.simulate_host``: the first input (2,) at time t [s] from state x (5,)."""
        ref_h = horizon_reference(ref, t, self.config)
        ref_h = type(ref_h)(*[np.asarray(a, float) for a in ref_h])
        U_init = None
        if self._guess is None:      # cold start: the reference feed-forward, as jaxrace.mpc.init_state
            U_init = np.asarray(feedforward(np.asarray(x, float), ref_h, self.vehicle, self.config))
        U, _, _, _ = self.solve(x, ref_h, u_prev, U_init=U_init)
        return U[0]
