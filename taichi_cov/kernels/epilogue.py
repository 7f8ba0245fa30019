"""The footprint step's epilogue: what the step needs of the kernel's sums, computed inside the same launch.

Mixin of :class:`~.footprint.CoverageField`; its ``@ti.func`` stages are inlined into the footprint kernel
after the per-agent sums (stage 3), so a step is still one launch. Per agent it gives

* a_i0..a_i5 as volume integrals in the body frame (eq. 16–21), exactly as
  ``Simulation.local_integrals`` computes them from the raw sums: R_1ᵀ of the world-frame position
  sum (the level-flight form when every agent flies level, as :func:`taichi_cov.model.kinematics.to_body`),
  the yaw/pitch combinations of eq. 20–21, times the voxel volume;
* the linear local law's command (:class:`taichi_cov.control.LinearLocalLaw`, eq. 39a–d), from per-agent
  gain and a-column inputs;
* the guards' inputs of appendix 6.1 (as ``HybridProtocol.guard_input``: ρ(p) ≤ outer shell radius or the
  outer agent, the distance to the waypoint of ζ1 or the current sub-waypoint of ζ3/ζ4, the wrapped yaw
  error), the twelve guards of :data:`taichi_cov.model.modes.EDGE_NAMES` and the mode they propose, in EDGES'
  priority order (as :func:`taichi_cov.protocol.automaton.next_modes`).

The NumPy functions named above are the references; the operations are theirs in their order, so on the
CPU the guards, their inputs and the level-flight integrals are bitwise theirs; under a general attitude
Taichi's fast math reassociates R_1ᵀ's sums of products (a_i1..a_i3 to ~1 ulp of the agent's largest
|a_ik|). ``tests/reference/test_step_epilogue.py`` pins both.
"""


import taichi as ti

from ..model.modes import EDGE_NAMES, N_SUBWAYPOINTS, Mode
from .exact import wrap_angle
from .block_field import _LAY
from .records import _PART

#: the automaton's guards (automaton.g_*) in the order :meth:`StepEpilogue._guards` computes them
GUARD_NAMES = ("g_local_to_global", "g_global_to_local", "g_global_to_transfer", "g_local_to_transfer",
               "g_transfer_to_local", "g_global_to_scan_move", "g_scan_move_to_global", "g_scan_move_to_transfer",
               "g_scan_move_to_local", "g_scan_move_to_scan_yaw", "g_scan_yaw_to_scan_move", "g_scan_yaw_to_transfer")
#: the automaton's edges in priority order, flattened: (source mode, target mode, index in GUARD_NAMES); bit k
#: of the epilogue's ``guards`` output is the guard of edge k (a guard not in GUARD_NAMES fails here, at import)
EDGE_TABLE = tuple((int(src), int(dst), GUARD_NAMES.index(guard))
                   for src, edges in EDGE_NAMES.items() for dst, guard in edges)


class StepEpilogue:
    """The epilogue stages of a :class:`~.footprint.CoverageField`'s footprint kernel."""

    @ti.func
    def _shell_norm(self, x, y, z, real: ti.template()):
        """ρ(p), the protocol's shell norm (geometry.shells.shell_norm), in ``real``: the axis-scaled ∞-norm
        with the field's ``shell_scale``, else the Euclidean norm (summed as np.linalg.norm)."""
        rho = real(0.0)
        if ti.static(self.use_scale):
            ss = ti.static(self.shell_scale)
            rho = ti.max(ti.abs(x) * real(ss[0]), ti.abs(y) * real(ss[1]), ti.abs(z) * real(ss[2]))
        else:
            rho = ti.sqrt(x * x + y * y + z * z)
        return rho

    @ti.func
    def _wrap_angle(self, d):
        """kinematics.wrap_angle, bitwise (:func:`.exact.wrap_angle`); a non-finite d stays as it is (the
        guards' |error| < ε3 then fails, as for NumPy's NaN)."""
        return wrap_angle(d, d)

    @ti.func
    def _team_level(self, io: ti.template(), first):
        """1 when every agent of the team whose rows start at ``first`` has Φ = Θ = 0 (kinematics.level_flight), else 0."""
        P = ti.static(self._cin)
        S = ti.static(self._sin)
        level = 1
        for b in range(first, first + ti.static(self.n_agents)):
            if io[b, S.roll] != 0:
                level = 0
            if io[b, P.pitch] != 0:
                level = 0
        return level

    @ti.func
    def _body_integrals(self, io: ti.template(), a, level):
        """a_i0..a_i5 (eq. 16–21) in the body frame times the voxel volume, as Simulation.local_integrals."""
        S = ti.static(self._sin)
        O = ti.static(self._sout)
        CO = ti.static(self._c_out)
        vol = self.lay[_LAY.voxel_volume]  # the layout's, at run time (deviation 110)
        # as reference.rotation's names; geometry.portable's values, computed by the host (issue 34)
        T = ti.static(self._trig)
        cp, sp, ct, st = io[a, T.cos_yaw], io[a, T.sin_yaw], io[a, T.cos_pitch], io[a, T.sin_pitch]
        cf, sf = io[a, T.cos_roll], io[a, T.sin_roll]
        v0 = io[a, CO + _PART.a_position]
        v1 = io[a, CO + _PART.a_position + 1]
        v2 = io[a, CO + _PART.a_position + 2]
        b0, b1, b2 = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        if level == 1:  # kinematics.to_body, level flight
            b0 = cp * v0 + sp * v1
            b1 = cp * v1 - sp * v0
            b2 = v2
        else:  # R_1ᵀ v with R_1 as reference.rotation, summed as np.einsum("nji,nj->ni") (left to right)
            b0 = ct * cp * v0 + ct * sp * v1 + (-st) * v2
            b1 = (sf * st * cp - cf * sp) * v0 + (sf * st * sp + cf * cp) * v1 + (sf * ct) * v2
            b2 = (cf * st * cp + sf * sp) * v0 + (cf * st * sp - sf * cp) * v1 + (cf * ct) * v2
        a_yaw = io[a, CO + _PART.a_yaw]
        a_pitch = io[a, CO + _PART.a_pitch]
        av = ti.Vector([io[a, CO + _PART.a0], b0, b1, b2,
                        a_yaw * sf / ct + a_pitch * cf,  # eq. 20
                        a_yaw * cf / ct - a_pitch * sf]) * vol  # eq. 21
        for k in ti.static(range(6)):
            io[a, O.a + k] = av[k]
        # the linear local law (eq. 39a–d): command = gains ⊙ a[a_columns]
        for k in ti.static(range(4)):
            col = ti.cast(io[a, S.a_columns + k], ti.i32)
            v = ti.f64(0.0)
            for j in ti.static(range(6)):
                if col == j:
                    v = av[j]
            io[a, O.command + k] = io[a, S.gains + k] * v

    @ti.func
    def _guards(self, io: ti.template(), a):
        """The guards' inputs (HybridProtocol.guard_input), the twelve guards (automaton.g_*) as bits and the
        mode they propose (automaton.next_modes: the first edge out of the mode, in EDGES' order, that holds)."""
        P = ti.static(self._cin)
        S = ti.static(self._sin)
        O = ti.static(self._sout)
        CO = ti.static(self._c_out)
        T = ti.static(S.thresholds)
        x = io[a, P.position]
        y = io[a, P.position + 1]
        z = io[a, P.position + 2]
        mode = ti.cast(io[a, S.mode], ti.i32)
        is_outer = ti.cast(io[a, S.outer_agent] != 0, ti.i32)
        in_sub = is_outer | ti.cast(self._shell_norm(x, y, z, ti.f64) <= io[a, P.shell_outer], ti.i32)  # one-sided
        e = io[a, CO + _PART.e_hat_aug] * self.lay[_LAY.voxel_volume]  # ê_i on Q̂_i (eq. 12)
        # the distance to the target: the waypoint (ζ1) or the current sub-waypoint (ζ3, ζ4); none (+inf) else
        has_target = 0
        tc = ti.i32(S.target)  # the target's first column
        if mode == int(Mode.GLOBAL):
            has_target = 1
        if mode == int(Mode.SCAN_MOVE) or mode == int(Mode.SCAN_YAW):
            if io[a, S.has_subwaypoints] != 0:
                has_target = 1
                tc = S.subwaypoint
        dist = ti.f64(-1.0)
        if has_target == 1:
            dx = x - io[a, tc]
            dy = y - io[a, tc + 1]
            dz = z - io[a, tc + 2]
            dist = ti.sqrt(dx * dx + dy * dy + dz * dz)
        yaw_error = self._wrap_angle(io[a, P.yaw] - io[a, S.target_yaw])
        slow = ti.cast(ti.abs(e) < io[a, T], ti.i32)  # eq. 47
        near = has_target * ti.cast(dist < io[a, T + 1], ti.i32)
        at_pose = near * ti.cast(ti.abs(yaw_error) < io[a, T + 2], ti.i32)
        outside = (1 - is_outer) * (1 - in_sub)
        scan_done = ti.cast(io[a, S.wp_index] > N_SUBWAYPOINTS, ti.i32)  # "wp > 13"
        swept = ti.cast(io[a, S.yaw_swept] >= io[a, T + 3], ti.i32)
        value = [  # automaton's g_*, in GUARD_NAMES' order
            slow * in_sub,  # G(ζ0,ζ1)
            at_pose * (1 - slow) * in_sub,  # G(ζ1,ζ0)
            outside,  # G(ζ1,ζ2)
            outside,  # G(ζ0,ζ2)
            in_sub,  # G(ζ2,ζ0)
            at_pose * slow * in_sub,  # G(ζ1,ζ3)
            scan_done * slow * in_sub,  # G(ζ3,ζ1)
            outside,  # G(ζ3,ζ2)
            scan_done * (1 - slow) * in_sub,  # G(ζ3,ζ0)
            near * in_sub,  # G(ζ3,ζ4)
            swept * in_sub,  # G(ζ4,ζ3)
            outside,  # G(ζ4,ζ2)
        ]
        bits = ti.f64(0.0)
        new = mode
        taken = 0
        for k in ti.static(range(len(EDGE_TABLE))):
            src = ti.static(EDGE_TABLE[k][0])
            dst = ti.static(EDGE_TABLE[k][1])
            g = value[ti.static(EDGE_TABLE[k][2])]
            bits += ti.cast(g, ti.f64) * ti.f64(2.0 ** k)
            if mode == src and taken == 0 and g == 1:
                new = dst
                taken = 1
        if io[a, S.wp_index] < 1 or io[a, S.yaw_swept] < 0:  # GuardInput refuses these: the caller's NumPy says so
            new = -1
        io[a, O.next_mode] = ti.cast(new, ti.f64)
        io[a, O.guards] = bits
        io[a, O.in_subdomain] = ti.cast(in_sub, ti.f64)
        io[a, O.dist_to_target] = dist
        io[a, O.yaw_error] = yaw_error

    @ti.func
    def _epilogue(self, io: ti.template()):
        """Stage 4, all agents (serial): the body-frame integrals, the linear law and the guards (level flight
        is a team's: each environment's own)."""
        level = self._team_level(io, 0)
        for a in range(ti.static(self.n_rows)):
            if ti.static(self.n_envs > 1):
                if a % ti.static(self.n_agents) == 0:
                    level = self._team_level(io, a)
            self._body_integrals(io, a, level)
            self._guards(io, a)
