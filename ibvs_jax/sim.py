"""The closed loop: one jitted, dual-rate ``lax.scan`` (SPEC §1, §2.6, §3).

::

    contour → PH spline → feed-rate profile → interpolator ξ(t): f*(t), ḟ*(t)   (precomputed, same jit)
    outer scan, visual rate Tv = 20 ms:
        encoders → tip → camera → f_meas (noise, drops, outliers, delay d)
        e = f_meas − f*(t − d Tv) → controller → v_c → ṙ = J_I(f, Ẑ)⁻¹ v_c → q̇_cmd = J_R⁻¹ ṙ (DLS)
        depth Ẑ: fixed, or the observer (eq. 12–16) driven by encoder velocities
        inner scan, joint rate Tj = 1 ms (×20, q̇_cmd held): joint PI → τ (saturated) → dynamics

:func:`default_scenario` is the one documented place for every default of
SPEC §3. A :class:`Scenario` is a frozen-dataclass pytree: continuous
parameters are leaves (traced, differentiable), strings and sizes are static.

Size (~800 lines): the Scenario, its defaults and validation, and the one
scan share their static fields; the readable visual step stays here as the
reference of the lean one (``ibvs_jax._lean``), about a third is docstrings.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import camera as _camera
from . import contour as _contour
from . import controllers as _ctrl
from . import feedrate as _feedrate
from . import _batching, _lean
from ._compile import jit as _jit
from . import interpolator as _interp
from . import observer as _observer
from . import ph_spline as _ph
from . import robot as _robot
from . import _schedule_core as _schedules
from ._pytree import (
    as_float,
    check_choice,
    check_finite,
    check_nonnegative,
    check_positive,
    is_tracer,
    pytree_dataclass,
    static_field,
)
from .camera import CameraParams, NoiseParams
from .checks import (  # the choices live with the validation
    DEPTH_MODES, FEATURE_FILTERS, INTEGRATORS, OBSERVER_INPUTS, PROFILES,
)
from .controllers import CONTROLLERS, PIGains, SMCGains
from .observer import ObserverGains
from .robot import RobotParams


#: Rematerialisation in reverse mode (read when ``_simulate`` is traced: set
#: before the first call). Default: ``jax.checkpoint`` on the *outer* (visual)
#: step, so the forward pass stores only the loop carry per visual step and
#: the backward pass recomputes each step (its 20 joint steps included) once.
#: Chosen by measurement (BENCHMARKS.md, gradient table, ``python
#: benchmarks/bench_sim.py``): faster and 20× less scratch memory than storing
#: every residual. Set both False to store everything.
CHECKPOINT_OUTER = True
CHECKPOINT_INNER = False
#: Use :func:`robot.joint_hold` (fused) for the default integrator; False runs
#: :func:`robot.joint_hold_reference` (for benchmarks and the equality test).
FUSED_JOINT_LOOP = True
#: Run the visual step of :mod:`ibvs_jax._lean` (per-component scalars) instead
#: of the readable composition of the component functions below (the reference).
LEAN_STEP = True


@pytree_dataclass
class FeedRate:
    """Feed-rate limits along the image path (SPEC §2.3).

    Attributes:
      v: () feed rate, px/s (paper: 60).
      a: () acceleration limit, px/s².
      j: () jerk limit, px/s³ (S-curve only).
      profile: "scurve" or "trapezoid" (static).
      laps: laps of the contour (static).
    """

    v: jax.Array
    a: jax.Array
    j: jax.Array
    profile: str = static_field(default="scurve")
    laps: int = static_field(default=2)


@pytree_dataclass
class Calibration:
    """Errors of the controller's model with respect to the true plant.

    The controller, the observer and the Jacobians use the *model* camera and
    link lengths; the simulated plant uses the true ones.

    Attributes:
      mu_scale: () model focal length / true focal length.
      cam_rot: (3,) small-angle rotation error of the model camera (rotation
        vector, rad, applied in the camera frame).
      cam_pos: (3,) position error of the model camera centre, m (world).
      l_scale: (2,) model link lengths / true link lengths.
    """

    mu_scale: jax.Array
    cam_rot: jax.Array
    cam_pos: jax.Array
    l_scale: jax.Array


def make_calibration(mu_scale=1.0, cam_rot=(0.0, 0.0, 0.0), cam_pos=(0.0, 0.0, 0.0), l_scale=(1.0, 1.0)) -> Calibration:
    """Validated :class:`Calibration` (scales > 0, angles and offsets finite).

    Args:
      mu_scale: () model focal length / true focal length (1: exact).
      cam_rot: (3,) rotation-vector error of the model camera, rad (camera frame).
      cam_pos: (3,) position error of the model camera centre, m (world frame).
      l_scale: (2,) model link lengths / true link lengths.
    Returns:
      :class:`Calibration` (``Scenario.calib``).
    """
    rot = check_finite("calib.cam_rot", cam_rot)
    pos = check_finite("calib.cam_pos", cam_pos)
    if rot.shape != (3,):
        raise ValueError(f"calib.cam_rot must have shape (3,); got {rot.shape}.")
    if pos.shape != (3,):
        raise ValueError(f"calib.cam_pos must have shape (3,); got {pos.shape}.")
    return Calibration(
        mu_scale=as_float(check_positive("calib.mu_scale", mu_scale)),
        cam_rot=as_float(rot),
        cam_pos=as_float(pos),
        l_scale=as_float(check_positive("calib.l_scale", l_scale, shape=(2,))),
    )


@pytree_dataclass
class Scenario:
    """Everything one closed-loop run needs. Build it with :func:`default_scenario`
    or :func:`make_scenario`; derive variants with ``.replace(...)`` /
    :func:`dataclasses.replace` (then call :func:`validate_scenario` or
    :func:`make_scenario` again if you changed feed-rate limits: ``n_steps``
    is derived from them).

    Leaves (differentiable):
      robot, camera (the true plant), calib (model errors), smc, pi, p_gain (λ, 1/s),
      observer (k1, k2, k3), fixed_depth (m, used when ``depth_mode="fixed"``),
      observer_z0 (initial observer depth, m), noise, feed, path (the desired
      contour, a :class:`~ibvs_jax.ph_spline.PHSpline` in pixels),
      init_offset_px (2,) initial tip offset from the first contour point, px,
      e_int_limit () visual integrator clamp, px·s (inf: off),
      dls_w0 () manipulability below which DLS damping starts, m²; dls_lambda () m;
      schedule: None (the paper: constant gains, constant feed) or a
      :class:`~ibvs_jax.schedules.Schedule` (curvature-scheduled gains and/or feed
      rate; attach it with :func:`ibvs_jax.schedules.apply`),
      feature_filter_bw: None (the paper: the controller sees the raw image error) or
      () bandwidth ω_f of the feature filter on the image error the controller's
      proportional and sliding terms see, 1/s (issue 15; :func:`filtered_error`; a
      gain schedule with the filter on schedules ω_f too).

    Static:
      controller ∈ CONTROLLERS, depth_mode ∈ DEPTH_MODES, observer_input ∈
      OBSERVER_INPUTS ("command": paper eq. 16), interp_method ∈
      interpolator.METHODS, integrator ∈ INTEGRATORS, quantize_encoders,
      compare_delayed (compare the delayed measurement with the equally delayed
      command), p_feedforward, elbow ("up"/"down"), Tv, Tj (s), n_steps
      (visual steps simulated), truncated (n_steps deliberately shorter than
      the profile), joint_substeps (dynamics substeps per joint
      step), observer_substeps, loss_w_tracking, loss_w_chatter, feature_filter ∈
      FEATURE_FILTERS (with ``feature_filter_bw``: ``"predictive"``, the error predicted
      from the encoders and corrected by the camera; ``"lowpass"``; ``"calibrating"``, the
      encoders' position corrected by an online estimate of the calibration error,
      :func:`calibrating_update`).
    """

    robot: RobotParams
    camera: CameraParams
    calib: Calibration
    smc: SMCGains
    pi: PIGains
    p_gain: jax.Array
    observer: ObserverGains
    fixed_depth: jax.Array
    observer_z0: jax.Array
    noise: NoiseParams
    feed: FeedRate
    path: _ph.PHSpline
    init_offset_px: jax.Array
    e_int_limit: jax.Array
    dls_w0: jax.Array
    dls_lambda: jax.Array
    schedule: Any = None
    feature_filter_bw: Any = None
    feature_filter: str = static_field(default="predictive")
    controller: str = static_field(default="smc_tanh")
    depth_mode: str = static_field(default="observer")
    observer_input: str = static_field(default="command")
    interp_method: str = static_field(default="exact")
    integrator: str = static_field(default="euler")
    quantize_encoders: bool = static_field(default=True)
    compare_delayed: bool = static_field(default=True)
    p_feedforward: bool = static_field(default=True)
    elbow: str = static_field(default="up")
    Tv: float = static_field(default=0.02)
    Tj: float = static_field(default=0.001)
    n_steps: int = static_field(default=0)
    truncated: bool = static_field(default=False)
    joint_substeps: int = static_field(default=1)
    observer_substeps: int = static_field(default=1)
    loss_w_tracking: float = static_field(default=0.0)
    loss_w_chatter: float = static_field(default=0.0)

    @property
    def joint_steps_per_visual(self) -> int:
        return int(round(self.Tv / self.Tj))

    @property
    def lap_segments(self) -> int:
        return self.path.n_segments


# --------------------------------------------------------------------------- defaults

#: The default scenario's numbers (SPEC §3), in one place (``default_scenario`` reads them;
#: the arm's are ``robot.DEFAULTS``, the gains' each factory's defaults): ``feed_rate`` 60 px/s,
#: ``feed_acc`` 300 px/s², ``feed_jerk`` 3000 px/s³, ``laps`` 2 (metrics on lap 2), ``sigma_px``
#: 0.5 px, ``delay_steps`` 1 visual step, ``tilt_deg`` 15° (camera about the image x axis),
#: ``distance`` 1.0 m (camera to target), ``fixed_depth_factor`` 0.85 (fixed depth = 0.85 ×
#: nominal), ``Tv`` 0.02 s (50 Hz visual loop), ``Tj`` 0.001 s (1 kHz joint loop).
DEFAULTS = dict(
    feed_rate=60.0,  # px/s, paper
    feed_acc=300.0,  # px/s², assumed (0.2 s to full feed rate)
    feed_jerk=3000.0,  # px/s³, assumed
    laps=2,  # paper: metrics on lap 2
    sigma_px=0.5,  # px, assumed image noise
    delay_steps=1,  # visual steps, assumed
    tilt_deg=15.0,  # camera tilt about the image x axis, assumed
    distance=1.0,  # m, camera to target along the optical axis
    fixed_depth_factor=0.85,  # fixed depth = 0.85 × nominal (15 % calibration error)
    Tv=0.02,  # s, 50 Hz visual loop (paper)
    Tj=0.001,  # s, 1 kHz joint loop (assumed)
)


def _default_path() -> _ph.PHSpline:
    return _ph.fit_closed(_contour.from_image(_contour.default_image()))


_PATH_CACHE: dict = {}


def default_path() -> _ph.PHSpline:
    """PH spline through the contour extracted from the built-in image (cached per dtype)."""
    key = bool(jax.config.jax_enable_x64)
    if key not in _PATH_CACHE:
        _PATH_CACHE[key] = _default_path()
    return _PATH_CACHE[key]


def default_scenario(**overrides) -> Scenario:
    """The default scenario of SPEC §3 (see :data:`DEFAULTS` and the factories
    ``robot.default_robot``, ``camera.default_camera``, ``controllers.make_*``,
    ``observer.make_observer_gains``). Keyword overrides go to :func:`make_scenario`.

    Args:
      **overrides: any argument of :func:`make_scenario` (``controller="pi"``,
        ``depth_mode="fixed"``, ``feed_rate=120.0`` px/s, ``sigma_px=1.0`` px, ...).
    Returns:
      The validated :class:`Scenario`: SMC-tanh with the depth observer, σ = 0.5 px,
      60 px/s, 2 laps, 50 Hz / 1 kHz (1,774 visual steps).
    """
    return make_scenario(**overrides)


def make_scenario(
    *,
    path: _ph.PHSpline | None = None,
    image=None,
    robot: RobotParams | None = None,
    camera: CameraParams | None = None,
    calib: Calibration | None = None,
    smc: SMCGains | None = None,
    pi: PIGains | None = None,
    p_gain: float = 4.0,
    observer: ObserverGains | None = None,
    fixed_depth: float | None = None,
    observer_z0: float | None = None,
    noise: NoiseParams | None = None,
    sigma_px: float | None = None,
    feed_rate: float | None = None,
    feed_acc: float | None = None,
    feed_jerk: float | None = None,
    profile: str = "scurve",
    laps: int | None = None,
    init_offset_px=(0.0, 0.0),
    e_int_limit: float = math.inf,
    dls_w0: float = 2e-3,
    dls_lambda: float = 0.02,
    controller: str = "smc_tanh",
    depth_mode: str = "observer",
    observer_input: str = "command",
    interp_method: str = "exact",
    integrator: str = "euler",
    quantize_encoders: bool = True,
    compare_delayed: bool = True,
    p_feedforward: bool = True,
    elbow: str = "up",
    Tv: float | None = None,
    Tj: float | None = None,
    settle_s: float = 0.5,
    n_steps: int | None = None,
    joint_substeps: int = 1,
    observer_substeps: int = 1,
    loss_w_tracking: float = 0.0,
    loss_w_chatter: float = 0.0,
    feature_filter_bw: float | None = None,
    feature_filter: str = "predictive",
) -> Scenario:
    """Build and validate a :class:`Scenario` (every check runs here, before tracing).

    ``image`` (array or file path) replaces the built-in object: its contour is
    extracted and fitted. By default ``n_steps`` covers the feed-rate profile
    plus ``settle_s`` seconds at rest; an explicit ``n_steps`` may be shorter
    (a truncated run, e.g. for short-horizon gradient checks; ``truncated`` is
    then set and the lap-2 metrics cover only what was simulated).
    Every argument is keyword-only; ``None`` means the default of SPEC §3
    (:data:`DEFAULTS` and each component's factory).

    Args:
      path: the desired contour, a :class:`~ibvs_jax.ph_spline.PHSpline` in pixels
        (default: the built-in object's). Give ``path`` or ``image``, not both.
      image: (H, W) or (H, W, 3) 8-bit image, or an image file path: its contour
        is extracted (:func:`~ibvs_jax.contour.from_image`), checked against the
        image and the arm's reach, and fitted.
      robot: the true arm, :class:`~ibvs_jax.robot.RobotParams` (default
        :func:`~ibvs_jax.robot.default_robot`).
      camera: the true camera, :class:`~ibvs_jax.camera.CameraParams` (default: 1.0 m
        from (0.35, 0, 0) m, tilted 15°).
      calib: the controller model's errors, :class:`Calibration` (default: none).
      smc: SMC gains (default :func:`~ibvs_jax.controllers.make_smc_gains`).
      pi: PI gains (default :func:`~ibvs_jax.controllers.make_pi_gains`).
      p_gain: () λ of the P law, 1/s.
      observer: depth-observer gains (default
        :func:`~ibvs_jax.observer.make_observer_gains`).
      fixed_depth: () depth used with ``depth_mode="fixed"``, m (default 0.85 × the
        nominal depth at the image centre: a 15 % calibration error).
      observer_z0: () the observer's initial depth, m (default ``fixed_depth``).
      noise: the image-measurement model, :class:`~ibvs_jax.camera.NoiseParams`.
      sigma_px: () shortcut for the Gaussian image noise, px (overrides
        ``noise.sigma_px``).
      feed_rate: () V, px/s (default 60).  feed_acc: () A, px/s² (300).
      feed_jerk: () J, px/s³ (3000; S-curve only).
      profile: feed-rate profile, ``"scurve"`` or ``"trapezoid"``.
      laps: laps of the contour, 1–20 (default 2; the metrics score lap 2).
      init_offset_px: (2,) initial tip offset from the first contour point, px.
      e_int_limit: () clamp of the visual integrator ∫e, px·s (inf: no clamp).
      dls_w0: () manipulability below which damped least squares starts, m².
      dls_lambda: () the damping λ_max at the singularity, m.
      controller: one of :data:`~ibvs_jax.controllers.CONTROLLERS`.
      depth_mode: ``"fixed"``, ``"observer"`` (eq. 12–16) or ``"true"`` (the exact
        depth, a reference).
      observer_input: the observer's output y: ``"command"`` (f*, paper eq. 16)
        or ``"measured"`` (the noisy, delayed measurement).
      interp_method: interpolator, one of ``interpolator.METHODS``.
      integrator: joint-level dynamics integrator, ``"euler"`` (semi-implicit) or ``"rk4"``.
      quantize_encoders: round the encoder readings to whole counts
        (straight-through gradient); off for finite-difference checks.
      compare_delayed: compare the measurement of frame k − d with the command of
        the same instant (True) or with the current command.
      p_feedforward: add ḟ* to the P law.
      elbow: inverse-kinematics branch of the start pose, ``"up"`` or ``"down"``.
      Tv: visual period, s (0.02).  Tj: joint period, s (0.001); Tv/Tj an integer.
      settle_s: time simulated at rest after the profile ends, s.
      n_steps: visual steps to simulate (default: the profile plus ``settle_s``).
      joint_substeps: dynamics substeps per joint step, 1–100.
      observer_substeps: observer substeps per visual step, 1–100.
      loss_w_tracking: weight of the RMS tracking error in :func:`~ibvs_jax.batch.loss`.
      loss_w_chatter: weight of the chattering index in :func:`~ibvs_jax.batch.loss`.
      feature_filter_bw: None (default, the paper) or the bandwidth ω_f > 0 of the
        feature filter on the controller's image error, 1/s (:func:`filtered_error`).
      feature_filter: its kind, one of :data:`FEATURE_FILTERS` (:func:`filtered_error`).
    Returns:
      The validated :class:`Scenario`.
    Raises:
      ValueError: a value out of range (the message names the field, the value
        and what is allowed); TypeError: a wrong type.
    """
    check_choice("controller", controller, CONTROLLERS)
    check_choice("depth_mode", depth_mode, DEPTH_MODES)
    check_choice("observer_input", observer_input, OBSERVER_INPUTS)
    check_choice("feature_filter", feature_filter, FEATURE_FILTERS)
    if feature_filter != FEATURE_FILTERS[0] and feature_filter_bw is None:
        raise ValueError(f"feature_filter={feature_filter!r} needs feature_filter_bw=... (the filter's bandwidth, "
                         f"1/s > 0); without a bandwidth there is no filter.")
    check_choice("interp_method", interp_method, _interp.METHODS)
    check_choice("integrator", integrator, INTEGRATORS)
    check_choice("profile", profile, PROFILES)
    check_choice("elbow", elbow, ("up", "down"))
    for name, flag in (("quantize_encoders", quantize_encoders), ("compare_delayed", compare_delayed),
                       ("p_feedforward", p_feedforward)):
        if not isinstance(flag, (bool, np.bool_)):
            raise TypeError(f"{name} must be a bool; got {flag!r}.")
    Tv = DEFAULTS["Tv"] if Tv is None else float(check_positive("Tv", Tv, "s"))
    Tj = DEFAULTS["Tj"] if Tj is None else float(check_positive("Tj", Tj, "s"))
    ratio = Tv / Tj
    if Tj > Tv or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ValueError(f"Tv must be an integer multiple of Tj; got Tv={Tv!r} s, Tj={Tj!r} s (ratio {ratio:.6g}).")
    laps = DEFAULTS["laps"] if laps is None else laps
    if isinstance(laps, bool) or not isinstance(laps, (int, np.integer)) or not 1 <= laps <= 20:
        raise ValueError(f"laps must be an integer in [1, 20]; got {laps!r}.")
    for name, val in (("joint_substeps", joint_substeps), ("observer_substeps", observer_substeps)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or not 1 <= val <= 100:
            raise ValueError(f"{name} must be an integer in [1, 100]; got {val!r}.")
    check_nonnegative("settle_s", settle_s, "s")
    check_nonnegative("loss_w_tracking", loss_w_tracking)
    check_nonnegative("loss_w_chatter", loss_w_chatter)

    camera = _camera.default_camera(tilt_deg=DEFAULTS["tilt_deg"], distance=DEFAULTS["distance"]) if camera is None else camera
    if not isinstance(camera, CameraParams):
        raise TypeError(f"camera must be a CameraParams; got {type(camera).__name__}.")
    robot = _robot.default_robot() if robot is None else robot
    if not isinstance(robot, RobotParams):
        raise TypeError(f"robot must be a RobotParams; got {type(robot).__name__}.")
    if path is None:
        if image is None:
            path = default_path()
        else:
            pts = _contour.from_image(image)
            _contour.check_in_workspace(pts, camera, robot)
            path = _ph.fit_closed(pts)
    elif image is not None:
        raise ValueError("give either path or image, not both.")
    if not isinstance(path, _ph.PHSpline):
        raise TypeError(f"path must be a PHSpline (ibvs_jax.ph_spline.fit_closed); got {type(path).__name__}.")

    nominal_depth = float(_nominal_depth(camera))
    fixed_depth = DEFAULTS["fixed_depth_factor"] * nominal_depth if fixed_depth is None else fixed_depth
    fixed_depth = float(check_positive("fixed_depth", fixed_depth, "m"))
    observer_z0 = fixed_depth if observer_z0 is None else float(check_positive("observer_z0", observer_z0, "m"))

    if noise is None:
        noise = _camera.make_noise(
            sigma_px=DEFAULTS["sigma_px"] if sigma_px is None else sigma_px, delay_steps=DEFAULTS["delay_steps"]
        )
    elif sigma_px is not None:
        noise = noise.replace(sigma_px=as_float(check_nonnegative("sigma_px", sigma_px, "px")))
    v = DEFAULTS["feed_rate"] if feed_rate is None else feed_rate
    a = DEFAULTS["feed_acc"] if feed_acc is None else feed_acc
    j = DEFAULTS["feed_jerk"] if feed_jerk is None else feed_jerk
    feed = FeedRate(
        v=as_float(check_positive("feed_rate", v, "px/s")),
        a=as_float(check_positive("feed_acc", a, "px/s²")),
        j=as_float(check_positive("feed_jerk", j, "px/s³")),
        profile=profile,
        laps=int(laps),
    )
    duration = float(_profile_duration(feed, path))
    full_steps = int(math.ceil((duration + settle_s) / Tv)) + 1
    if n_steps is None:
        n_steps = full_steps
    elif isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1 visual steps; got {n_steps!r}.")
    truncated = int(n_steps) * Tv < duration

    sc = Scenario(
        robot=robot,
        camera=camera,
        calib=make_calibration() if calib is None else calib,
        smc=_ctrl.make_smc_gains() if smc is None else smc,
        pi=_ctrl.make_pi_gains() if pi is None else pi,
        p_gain=as_float(check_positive("p_gain", p_gain, "1/s")),
        observer=_observer.make_observer_gains() if observer is None else observer,
        fixed_depth=as_float(fixed_depth),
        observer_z0=as_float(observer_z0),
        noise=noise,
        feed=feed,
        path=path,
        init_offset_px=as_float(_check_shape("init_offset_px", check_finite("init_offset_px", init_offset_px), (2,))),
        e_int_limit=as_float(math.inf if e_int_limit == math.inf else check_positive("e_int_limit", e_int_limit, "px·s")),
        dls_w0=as_float(check_positive("dls_w0", dls_w0, "m²")),
        dls_lambda=as_float(check_nonnegative("dls_lambda", dls_lambda, "m")),
        feature_filter_bw=None if feature_filter_bw is None else as_float(
            check_positive("feature_filter_bw", feature_filter_bw, "1/s")),
        feature_filter=feature_filter,
        controller=controller,
        depth_mode=depth_mode,
        observer_input=observer_input,
        interp_method=interp_method,
        integrator=integrator,
        quantize_encoders=bool(quantize_encoders),
        compare_delayed=bool(compare_delayed),
        p_feedforward=bool(p_feedforward),
        elbow=elbow,
        Tv=Tv,
        Tj=Tj,
        n_steps=int(n_steps),
        truncated=bool(truncated),
        joint_substeps=int(joint_substeps),
        observer_substeps=int(observer_substeps),
        loss_w_tracking=float(loss_w_tracking),
        loss_w_chatter=float(loss_w_chatter),
    )
    _check_start_reachable(sc)
    return validate_scenario(sc)


def _check_shape(name, arr, shape):
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got shape {arr.shape}.")
    return arr


# make_scenario's numbers from concrete inputs, each one small program: run op by op they were
# ~50 eager dispatches, each compiled on its own (1.2 s of a process's first make_scenario).
@jax.jit
def _nominal_depth(camera: CameraParams) -> jax.Array:
    return _camera.depth(camera, _camera.back_project(camera, jnp.stack([camera.u0, camera.v0])))


@jax.jit
def _start_point(camera: CameraParams, path: _ph.PHSpline, offset: jax.Array) -> jax.Array:
    return _camera.back_project(camera, path.point(jnp.zeros((), offset.dtype)) + offset)


@jax.jit
def _profile_duration(feed: FeedRate, path: _ph.PHSpline) -> jax.Array:
    return _profile(feed, path).duration


def _check_start_reachable(sc: Scenario) -> None:
    start = np.asarray(_start_point(sc.camera, sc.path, sc.init_offset_px))
    r = float(np.hypot(*start))
    l = np.asarray(sc.robot.l)
    if not (abs(l[0] - l[1]) < r < l[0] + l[1]):
        raise ValueError(
            f"the start point {start.round(4).tolist()} m (first contour point + init_offset_px) is outside the arm's "
            f"reach ({abs(l[0] - l[1]):.3f} m < r < {l[0] + l[1]:.3f} m); got r = {r:.4f} m."
        )


def validate_scenario(sc: Scenario) -> Scenario:
    """Re-run the static checks on a (possibly ``.replace``-d) scenario: static
    choices, concrete leaves finite, ``n_steps`` long enough. Returns ``sc``."""
    if not isinstance(sc, Scenario):
        raise TypeError(f"expected a Scenario; got {type(sc).__name__}.")
    from . import checks as _checks  # late import: checks imports this module

    if sc.schedule is not None and not isinstance(sc.schedule, _schedules.Schedule):
        raise TypeError(f"schedule must be None or a Schedule (ibvs_jax.schedules.apply); got {type(sc.schedule).__name__}.")
    _checks.check_scenario(sc)  # signs, ranges, shapes, dtypes, horizon, contour in view and reach
    check_choice("controller", sc.controller, CONTROLLERS)
    check_choice("depth_mode", sc.depth_mode, DEPTH_MODES)
    check_choice("observer_input", sc.observer_input, OBSERVER_INPUTS)
    check_choice("feature_filter", sc.feature_filter, FEATURE_FILTERS)
    check_choice("interp_method", sc.interp_method, _interp.METHODS)
    check_choice("integrator", sc.integrator, INTEGRATORS)
    check_choice("profile", sc.feed.profile, PROFILES)
    leaves = jax.tree_util.tree_leaves_with_path(sc)
    if any(is_tracer(x) for _, x in leaves):
        return sc
    for kp, x in leaves:
        arr = np.asarray(x)
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr) | np.isposinf(arr)):
            raise ValueError(f"scenario{jax.tree_util.keystr(kp)} must be finite; got {arr!r}.")
    if sc.schedule is not None and sc.schedule.on_feed:
        duration, s_end, total = (float(x) for x in _schedules.warped_reach(sc))
        if s_end < total * (1 - 1e-6):
            duration = math.inf  # the warped command does not reach the end within n_steps
    else:
        duration = float(_profile_duration(sc.feed, sc.path))
    if sc.n_steps * sc.Tv < duration and not sc.truncated:
        raise ValueError(
            f"n_steps = {sc.n_steps} visual steps ({sc.n_steps * sc.Tv:.2f} s) is shorter than the feed-rate profile "
            f"({duration:.2f} s); rebuild (with a feed schedule: ibvs_jax.schedules.apply) the scenario with make_scenario(...) after changing the feed rate, or pass n_steps=... to "
            f"make_scenario for a deliberately truncated run."
        )
    return sc


# --------------------------------------------------------------------------- model pieces


def _profile(feed: FeedRate, path: _ph.PHSpline):
    total = feed.laps * path.length
    if feed.profile == "trapezoid":
        return _feedrate.trapezoid(total, feed.v, feed.a)
    return _feedrate.scurve(total, feed.v, feed.a, feed.j)


def profile(sc: Scenario):
    """The scenario's feed-rate profile over ``laps`` laps of the path: the S-curve or
    trapezoid of ``sc.feed``, or with a feed schedule its time warp
    (:func:`ibvs_jax.schedules.warped_profile`, sampled on the ``n_steps`` + 1 visual grid points)."""
    if sc.schedule is not None and sc.schedule.on_feed:
        return _schedules.warped_profile(sc)
    return _profile(sc.feed, sc.path)


def _rodrigues(w: jax.Array) -> jax.Array:
    """Rotation matrix of a rotation vector (3,), gradient-safe at 0."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    K = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=w.dtype)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def model_camera(sc: Scenario) -> CameraParams:
    """The camera the controller believes in: true camera with ``calib`` errors."""
    c = sc.calib
    return sc.camera.replace(
        mu=sc.camera.mu * c.mu_scale,
        R_wc=sc.camera.R_wc @ _rodrigues(c.cam_rot),
        t_wc=sc.camera.t_wc + c.cam_pos,
    )


def model_robot(sc: Scenario) -> RobotParams:
    """The arm the controller believes in (link lengths scaled by ``calib.l_scale``)."""
    return sc.robot.replace(l=sc.robot.l * sc.calib.l_scale)


# --------------------------------------------------------------------------- rollout


class Rollout(NamedTuple):
    """Time series at the visual rate; leading axis T = ``n_steps`` (a seed axis
    comes first under :func:`jax.vmap`). Pixels unless stated.

    t [T] s; f [T,2] true (noise-free) projected tip; f_star [T,2] command;
    f_star_dot [T,2] px/s; f_meas [T,2] measurement used by the controller
    (delayed); f_ref [T,2] command it was compared with; e [T,2] = f_meas − f_ref;
    v_c [T,2] px/s; q, qd [T,2] rad, rad/s (true, at the start of the visual
    step); qd_cmd [T,2] rad/s; p_dot [T,2] m/s tip velocity of the controller's model
    (J_R(q̂) q̇_est from the encoders; drives the observer); tau [T,2] N·m (mean over the 20 joint steps);
    tau_peak [T,2] max |τ| within the step; dtau [T] Σ|Δτ| over the joint steps
    (chattering); z_hat [T] m depth used in J_I; z_true [T] m true tip depth;
    xi [T] interpolator parameter (unwrapped: lap 2 is ξ ∈ [N, 2N)); dropped,
    outlier, out_of_view, near_singular [T] bool; saturated [T] int joint steps
    with a saturated torque; finite [T] bool all state finite.
    """

    t: jax.Array
    f: jax.Array
    f_star: jax.Array
    f_star_dot: jax.Array
    f_meas: jax.Array
    f_ref: jax.Array
    e: jax.Array
    v_c: jax.Array
    q: jax.Array
    qd: jax.Array
    qd_cmd: jax.Array
    p_dot: jax.Array
    tau: jax.Array
    tau_peak: jax.Array
    dtau: jax.Array
    z_hat: jax.Array
    z_true: jax.Array
    xi: jax.Array
    dropped: jax.Array
    outlier: jax.Array
    out_of_view: jax.Array
    near_singular: jax.Array
    saturated: jax.Array
    finite: jax.Array


class _Carry(NamedTuple):
    joint: _robot.JointState
    tau_prev: jax.Array
    e_int: jax.Array
    x_hat: jax.Array
    f_last: jax.Array
    meas_buf: jax.Array
    vc_buf: jax.Array
    e_hat: Any = None  # the filtered image error (2,) px, with ``feature_filter_bw``
    p_buf: Any = None  # the encoders' image positions of the last d + 1 steps (d+1, 2) px, predictive filter
    cal: Any = None  # the calibrating filter's (θ (2, 3) px, P (3, 3)), see calibrating_update


#: The calibrating filter's residual model: regressor scale (px) and prior covariance P₀ = CAL_P0·I
#: (px²: a prior std of 5 px per coefficient, against the filter's nominal 1 px² of frame noise).
CAL_REGRESSOR_PX = _lean._sim_cal_regressor_px  # 100 px (one number, for both loop steps)
CAL_P0 = 25.0


def filter_alpha(bw: jax.Array, Tv: float) -> jax.Array:
    """Gain ``α = 1 − exp(−ω_f T_v)`` of the feature filter (the exact discretisation of
    ``ê̇ = ω_f (e − ê)`` with ``e`` held over the visual period); ω_f 1/s, any shape."""
    return -jnp.expm1(-bw * Tv)


def filtered_error(e_hat: jax.Array, e: jax.Array, alpha: jax.Array, pred: jax.Array | None = None) -> jax.Array:
    """One step of the feature filter on the image error ``e = f_meas − f_ref`` (px; issue 15):

        ê_k = ê⁻ + α_k (e_k − ê⁻),   ê⁻ = ê_{k−1} + Δ_k

    ``"lowpass"`` (``pred=None``, Δ = 0): a first-order low-pass. ``"predictive"``: Δ_k the
    error's change predicted from the encoders, ``(f̂_{k−d} − f̂_{k−d−1}) − (f_ref,k −
    f_ref,k−1)`` with ``f̂ = Π̂(FK̂(q_enc))`` the encoder reading projected through the
    controller's models of the arm and the camera (:func:`model_robot`, :func:`model_camera`),
    over the interval the (d-frame delayed) measurement covers — so the camera corrects only
    what the encoders do not explain (a complementary filter: encoders at high frequency,
    camera at low frequency). Calibration errors (``calib``) make the predicted motion wrong
    in proportion; the camera removes that at the rate ω_f. Pixel noise reaches the velocity
    command attenuated by ~√(α/(2−α)) (white noise); the lag is ~1/ω_f on the low-pass's whole
    error but only on the prediction's error with the predictive filter. (Predicting through
    the interaction matrix with the observer's depth instead was measured first: the tuned
    observer's depth is too far off for a low ω_f, docs/schedules.md.) The integral ``∫e``
    keeps the raw error. With the gain schedule on, ω_f is scheduled along the path like the
    gains (``schedule.filter``). A held frame (dropped, out of view) repeats the last measurement,
    which the predictive filter compares with the prediction for the new instant. In the loop ê starts at the arm's first error ``f₀ − f_ref,0``
    (noise-free: the arm is at rest, where a real system would average a few frames).

    The third kind, ``"calibrating"``, does not filter the error: see :func:`calibrating_update`.

    Shapes: (…, 2) px (``pred``: Δ_k, (…, 2) px); ``alpha`` broadcasts.
    """
    prior = e_hat if pred is None else e_hat + pred
    return prior + alpha * (e - prior)


def calibrating_update(theta: jax.Array, P: jax.Array, x: jax.Array, r: jax.Array, q: jax.Array):
    """One Kalman step of the ``"calibrating"`` feature filter's calibration estimate (issue 15).

    The camera and the encoders disagree by the calibration error; locally that is an affine map
    of the image, ``r = f_meas − f̂_enc ≈ θ x + noise`` with ``x = ((f̂_enc − c)/CAL_REGRESSOR_PX,
    1)``, ``f̂_enc`` the encoder reading (of the frame's instant) through the model arm and camera
    and ``c`` the contour's start point. θ is estimated as a random walk (process noise ``q I``
    per frame, measurement noise 1 px²; a recursive least squares that cannot wind up while the
    arm rests):

        P⁻ = P + q I,   g = P⁻ x / (1 + xᵀ P⁻ x),   θ ← θ + (r − θ x) gᵀ,   P ← P⁻ − g xᵀ P⁻

    with ``q = α²`` (α of ``feature_filter_bw`` = ω_f: the steady gain ≈ α, the memory ≈ 1/ω_f),
    and the controller sees ``f̂ = f̂_enc(now) + θ x(now)``: the encoders' position, corrected by
    the camera — the pixel noise averaged over ~1/ω_f and no frame delay. The filter assumes a
    nominal frame noise of 1 px² (not the scenario's ``sigma_px``: the controller does not know it),
    so ``q`` is relative to it and "memory ≈ 1/ω_f" holds for that nominal noise. (A held frame,
    dropped or out of view, is regressed like a new one, paired with the encoders of the instant it
    stands for.)

    Args: theta (2, 3) px; P (3, 3) px²; x (3,); r (2,) px; q () px² (relative to the nominal 1 px²).
    Returns: (theta, P).
    """
    Pm = P + q * jnp.eye(3, dtype=P.dtype)
    Px = Pm @ x
    g = Px / (1.0 + x @ Px)
    theta = theta + (r - theta @ x)[:, None] * g[None, :]
    return theta, Pm - g[:, None] * Px[None, :]


def command_trajectory(sc: Scenario) -> _interp.InterpolatedPath:
    """The interpolator's output over the whole horizon (``n_steps`` visual steps)."""
    return _interp.interpolate(sc.path, profile(sc), sc.Tv, sc.n_steps, sc.interp_method)


def _scheduled_gains(sc: Scenario, g: dict) -> tuple:
    """(smc, pi) with this step's schedule multipliers ``g`` (name → ()) applied."""
    smc, pi = sc.smc, sc.pi
    if not g:
        return smc, pi
    if sc.controller == "pi":
        return smc, pi.replace(Kp=pi.Kp * g["Kp"], Ki=pi.Ki * g["Ki"])
    return smc.replace(**{n: getattr(smc, n) * g[n] for n in g}), pi


def initial_joint_angles(sc: Scenario) -> jax.Array:
    """IK of the world point under the first contour pixel (+ ``init_offset_px``)."""
    start_px = sc.path.point(jnp.zeros((), sc.init_offset_px.dtype)) + sc.init_offset_px
    return _robot.inverse_kinematics(sc.robot, _camera.back_project(sc.camera, start_px), elbow=sc.elbow)


def _z_estimate(sc: Scenario, x_hat: jax.Array, z_true: jax.Array) -> jax.Array:
    """The depth the controller uses, m: the observer's, the true one (oracle) or the fixed one."""
    if sc.depth_mode == "observer":
        return _observer.depth_estimate(x_hat)
    if sc.depth_mode == "true":  # oracle, for reference runs and tests
        return z_true
    return sc.fixed_depth


class _Loop(NamedTuple):
    """The closed loop, ready to scan: ``step(carry, xs) -> (carry, signals)``
    (one visual step, *not* checkpointed; ``signals``: dict with the keys of
    ``_SIGNAL_SIZES``, a two-component signal as a (2,) array or a pair of
    scalars — :func:`_pack` takes either)."""

    step: object
    carry0: object
    xs: tuple
    cmd: _interp.InterpolatedPath
    f_ref: jax.Array
    ref: jax.Array  # () batched like the key, differentiated like the scenario (_batching.loop_ref)


def _loop(sc: Scenario, key: jax.Array) -> _Loop:
    # The desired contour is data (extracted from the image), not a parameter:
    # no gradient flows into its ~10⁴ spline coefficients (that would be a
    # scatter-add per spline evaluation in the reverse pass).
    sc = sc.replace(path=jax.lax.stop_gradient(sc.path))
    dtype = sc.fixed_depth.dtype
    T = sc.n_steps
    n_sub = sc.joint_steps_per_visual
    d = sc.noise.delay_steps
    prof = profile(sc)
    cmd = _interp.interpolate(sc.path, prof, sc.Tv, T, sc.interp_method)
    # Curvature-scheduled gains at the command's arc length (issue 15): per-step multipliers, data of the scan.
    gmul = (_schedules.gain_multipliers(sc, prof.distance(jnp.arange(T, dtype=dtype) * sc.Tv))
            if sc.schedule is not None and sc.schedule.on_gains else {})
    draws = _camera.draw_measurement(key, T, dtype, sc.noise)  # only the kinds of noise the model has
    f_ref_all = cmd.f_star
    if sc.compare_delayed and d > 0:
        f_ref_all = jnp.concatenate([jnp.repeat(cmd.f_star[:1], d, axis=0), cmd.f_star[:-d]], axis=0)

    # The feature filter's per-step gain α_k (T,), scheduled like the gains (or None: no filter).
    alpha = filt = None
    if sc.feature_filter_bw is not None:
        bw = sc.feature_filter_bw * gmul.pop("filter", jnp.ones((T,), dtype))
        alpha = filter_alpha(bw, sc.Tv)
        predictive = sc.feature_filter == "predictive"
        # The predictive filter's reference increment f_ref,k − f_ref,k−1 (data of the scan).
        filt = (alpha, jnp.concatenate([jnp.zeros((1, 2), dtype), f_ref_all[1:] - f_ref_all[:-1]], 0)
                if predictive else None)
    calibrating = filt is not None and sc.feature_filter == "calibrating"
    cam_m = model_camera(sc)
    rob_m = model_robot(sc)
    c0m = jnp.stack([cam_m.u0, cam_m.v0])

    q0 = initial_joint_angles(sc)
    js0 = _robot.init_joint_state(sc.robot, q0, quantize_encoders=sc.quantize_encoders)
    f0 = _camera.project(sc.camera, _robot.forward_kinematics(sc.robot, q0))
    y0 = cmd.f_star[0] if sc.observer_input == "command" else f0
    measured_obs = sc.depth_mode == "observer" and sc.observer_input == "measured" and d > 0
    x_hat0 = _observer.observer_init(y0 - c0m, sc.observer_z0)
    carry0 = _Carry(
        joint=js0,
        tau_prev=jnp.zeros(2, dtype),
        e_int=jnp.zeros(2, dtype),
        x_hat=x_hat0,
        f_last=f0,
        meas_buf=jnp.repeat(f0[None], max(d, 1), axis=0),
        # Camera velocities of the last d steps: the measured-input observer pairs the
        # delayed feature with the velocity of the same instant (the arm starts at rest).
        vc_buf=jnp.zeros((max(d, 1) if measured_obs else 1, 3), dtype),
        e_hat=None if alpha is None or calibrating else f0 - f_ref_all[0],
        p_buf=(jnp.repeat(_camera.project(cam_m, _robot.forward_kinematics(rob_m, js0.q_meas_prev))[None], d + 1, axis=0)
               if filt is not None and (filt[1] is not None or calibrating) else None),
        cal=(jnp.zeros((2, 3), dtype), CAL_P0 * jnp.eye(3, dtype=dtype)) if calibrating else None,
    )
    # The state starts from the scenario alone: tied to the seed and the scenario, so that vmap
    # batches and jvp differentiates the step in one pass (ibvs_jax._batching).
    ref = _batching.loop_ref(key, sc.replace(path=None), dtype)  # not the path: data, no gradient (above)
    carry0 = _batching.batched_like(carry0, ref)

    def inner(js, tau_prev, qd_cmd):
        # The fused hold (per-joint scalars, one contiguous vector per carried
        # quantity under vmap) for the default integrator; the generic
        # joint_step loop otherwise. Statistics live in the carry: no
        # per-joint-step stores.
        if sc.integrator == "euler" and sc.joint_substeps == 1 and FUSED_JOINT_LOOP:
            js, st = _robot.joint_hold(sc.robot, js, tau_prev, qd_cmd, sc.Tj, n_sub,
                                       quantize_encoders=sc.quantize_encoders)
        else:
            js, st = _robot.joint_hold_reference(sc.robot, js, tau_prev, qd_cmd, sc.Tj, n_sub, method=sc.integrator,
                                                 quantize_encoders=sc.quantize_encoders, substeps=sc.joint_substeps)
        return js, st.tau_last, st.tau_mean, st.tau_peak, st.dtau, st.n_saturated

    if CHECKPOINT_INNER:
        inner = jax.checkpoint(inner)

    def outer(c: _Carry, xs):
        f_star, f_star_dot, f_ref, draw, g, fx = xs
        smc, pi = _scheduled_gains(sc, g)
        js = c.joint
        q_m = _robot.quantize(sc.robot, js.q) if sc.quantize_encoders else js.q
        p_tip = _robot.forward_kinematics(sc.robot, js.q)
        f_true = _camera.project(sc.camera, p_tip)
        z_true = _camera.depth(sc.camera, p_tip)
        m = _camera.measure(sc.camera, sc.noise, f_true, c.f_last, draw)
        if d > 0:
            f_used = c.meas_buf[0]
            meas_buf = jnp.concatenate([c.meas_buf[1:], m.f_meas[None]], axis=0)
        else:
            f_used = m.f_meas
            meas_buf = c.meas_buf
        e = f_used - f_ref
        e_int = jnp.clip(c.e_int + e * sc.Tv, -sc.e_int_limit, sc.e_int_limit)
        e_hat, p_buf, cal = c.e_hat, c.p_buf, c.cal
        if p_buf is not None:  # the encoders' image points f̂ of steps k−d−1 … k (predictive, calibrating)
            f_enc = _camera.project(cam_m, _robot.forward_kinematics(rob_m, q_m))
            full = jnp.concatenate([p_buf, f_enc[None]], axis=0)
            p_buf = full[1:]
        if calibrating:  # RLS of the camera-vs-encoder residual; the controller sees f̂ − f* (now)
            a, _ = fx
            one = jnp.ones((1,), dtype)
            reg = lambda f: jnp.concatenate([(f - f_ref_all[0]) / CAL_REGRESSOR_PX, one])  # noqa: E731
            cal = calibrating_update(c.cal[0], c.cal[1], reg(full[1]), f_used - full[1], a * a)
            e_ctl = f_enc + cal[0] @ reg(f_enc) - f_star
        elif fx is not None:
            a, dref = fx
            pred = None
            if dref is not None:  # predictive: the encoders' motion over the measurement's interval
                pred = (full[1] - full[0]) - dref
            e_hat = e_ctl = filtered_error(c.e_hat, e, a, pred)
        else:
            e_ctl = e
        v_c = _ctrl.visual_control(
            sc.controller, e_ctl, e_int, f_star_dot, smc=smc, pi=pi, p_gain=sc.p_gain,
            feedforward=sc.p_feedforward,
        )
        z_hat = _z_estimate(sc, c.x_hat, z_true)
        r_dot = _ctrl.feature_to_tip_velocity(cam_m, f_used, z_hat, v_c)
        J_m = _robot.jacobian(rob_m, q_m)
        qd_cmd, near_sing = _ctrl.dls_solve(J_m, r_dot, sc.dls_w0, sc.dls_lambda)
        p_dot = jnp.sum(J_m * js.qd_est, axis=-1)  # model tip velocity J q̇_est (m/s), fusable
        vc_buf = c.vc_buf
        if sc.depth_mode == "observer":
            V_c = _camera.camera_velocity(cam_m, p_dot)
            if measured_obs:
                # y is the measurement of instant k − d: use V_c of that instant too
                # (the observer runs d frames behind, on consistent data).
                V_obs = c.vc_buf[0]
                vc_buf = jnp.concatenate([c.vc_buf[1:], V_c[None]], axis=0)
            else:
                V_obs = V_c
            y = (f_star if sc.observer_input == "command" else f_used) - c0m
            x_hat = _observer.observer_step(
                sc.observer, c.x_hat, y, V_obs, cam_m.mu, sc.Tv, substeps=sc.observer_substeps
            )
        else:
            x_hat = c.x_hat
        js_new, tau_last, tau_mean, tau_peak, dtau, nsat = inner(js, c.tau_prev, qd_cmd)
        finite = jnp.all(jnp.isfinite(js_new.q)) & jnp.all(jnp.isfinite(js_new.qd)) & jnp.all(jnp.isfinite(x_hat))
        # Only state-dependent signals leave the step (``_simulate`` packs them into one
        # vector per step: one dynamic-update-slice instead of ~20, measurably cheaper on CPU).
        out = dict(
            f=f_true, f_meas=f_used, v_c=v_c, q=js.q, qd=js.qd, qd_cmd=qd_cmd, p_dot=p_dot, tau=tau_mean, tau_peak=tau_peak,
            dtau=dtau, z_hat=z_hat, z_true=z_true, dropped=m.dropped, outlier=m.outlier, out_of_view=m.out_of_view,
            near_singular=near_sing, saturated=nsat, finite=finite,
        )
        new = _Carry(joint=js_new, tau_prev=tau_last, e_int=e_int, x_hat=x_hat, f_last=m.f_meas, meas_buf=meas_buf,
                     vc_buf=vc_buf, e_hat=e_hat, p_buf=p_buf, cal=cal)
        return new, out

    xs = (cmd.f_star, cmd.f_star_dot, f_ref_all, draws, gmul, filt)
    if LEAN_STEP and sc.integrator == "euler" and sc.joint_substeps == 1 and FUSED_JOINT_LOOP:
        # The same step on per-component scalars (ibvs_jax._lean; equal to round-off).
        step = _lean.make_step(sc, cam_m, rob_m, n_sub, d, measured_obs, filtered=filt is not None,
                               c_reg=f_ref_all[0] if calibrating else None)
        return _Loop(step, _lean.flatten_carry(carry0, d, measured_obs), xs, cmd, f_ref_all, ref)
    return _Loop(outer, carry0, xs, cmd, f_ref_all, ref)


def _simulate(sc: Scenario, key: jax.Array) -> Rollout:
    loop = _loop(sc, key)
    dtype = sc.fixed_depth.dtype

    def step(c, xs):
        c, sig = loop.step(c, xs)
        return c, _pack(sig, dtype)

    if CHECKPOINT_OUTER:
        step = jax.checkpoint(step)
    _, packed = jax.lax.scan(step, loop.carry0, loop.xs)
    sig = _unpack(packed, _SIGNAL_SIZES)
    cmd, f_ref_all, T = loop.cmd, loop.f_ref, sc.n_steps
    return Rollout(
        t=jnp.arange(T, dtype=dtype) * sc.Tv, f_star=cmd.f_star, f_star_dot=cmd.f_star_dot, f_ref=f_ref_all,
        e=sig["f_meas"] - f_ref_all, xi=cmd.xi, **sig,
    )


_BOOL_SIGNALS = ("dropped", "outlier", "out_of_view", "near_singular", "finite")
_INT_SIGNALS = ("saturated",)
_SIGNAL_SIZES = dict(f=2, f_meas=2, v_c=2, q=2, qd=2, qd_cmd=2, p_dot=2, tau=2, tau_peak=2, dtau=1, z_hat=1, z_true=1,
                     dropped=1, outlier=1, out_of_view=1, near_singular=1, saturated=1, finite=1)


def _pack(out: dict, dtype) -> jax.Array:
    parts = []
    for k in _SIGNAL_SIZES:
        v = out[k]
        parts += list(v) if isinstance(v, tuple) else [v]
    return jnp.concatenate([jnp.reshape(jnp.asarray(v).astype(dtype), (-1,)) for v in parts])


def _unpack(packed: jax.Array, sizes: dict) -> dict:
    res, i = {}, 0
    for k, n in sizes.items():
        x = packed[..., i:i + n] if n > 1 else packed[..., i]
        if k in _BOOL_SIGNALS:
            x = x > 0.5
        elif k in _INT_SIGNALS:
            x = jnp.round(x).astype(jnp.int32)
        res[k] = x
        i += n
    return res


_simulate_jit = _jit(_simulate, cache_key="sim._simulate")


def simulate(sc: Scenario, key: jax.Array) -> Rollout:
    """Run the closed loop once (jitted; retraces only when static fields change).

    Args:
      sc: the scenario.
      key: a PRNG key (``jax.random.key(seed)`` or ``PRNGKey``) for the image noise.
    Returns:
      :class:`Rollout` with leading axis T = ``sc.n_steps``.
    """
    validate_scenario(sc)
    from . import checks as _checks

    _checks.check_key(key)
    return _simulate_jit(sc, key)


# --------------------------------------------------------------------------- uncertainty


@pytree_dataclass
class Uncertainty:
    """Per-seed randomisation of the plant/model mismatch (robust tuning and
    robustness studies). Standard deviations; zero disables a term.

    Attributes:
      mu_scale: () relative focal-length calibration error (model μ̂ = μ (1 + σ n)).
      cam_rot: () camera orientation error, rad (per axis).
      cam_pos: () camera position error, m (per axis).
      l_scale: () relative link-length calibration error.
      depth_scale: () relative error of the fixed depth / observer initial depth.
      friction_scale: () log-normal spread of the true friction (B, Tc).
    """

    mu_scale: jax.Array
    cam_rot: jax.Array
    cam_pos: jax.Array
    l_scale: jax.Array
    depth_scale: jax.Array
    friction_scale: jax.Array


def make_uncertainty(mu_scale=0.0, cam_rot=0.0, cam_pos=0.0, l_scale=0.0, depth_scale=0.0, friction_scale=0.0) -> Uncertainty:
    """Validated :class:`Uncertainty` (all ≥ 0; relative terms < 0.5)."""
    vals = dict(mu_scale=mu_scale, cam_rot=cam_rot, cam_pos=cam_pos, l_scale=l_scale, depth_scale=depth_scale,
                friction_scale=friction_scale)
    for k, v in vals.items():
        check_nonnegative(f"uncertainty.{k}", v)
    for k in ("mu_scale", "l_scale", "depth_scale"):
        if float(vals[k]) >= 0.5:
            raise ValueError(f"uncertainty.{k} must be < 0.5 (a relative std); got {vals[k]!r}.")
    return Uncertainty(**{k: as_float(v) for k, v in vals.items()})


def perturb_scenario(sc: Scenario, unc: Uncertainty, key: jax.Array) -> Scenario:
    """One random draw of the model/plant mismatch around ``sc`` (pure; vmap over keys)."""
    dtype = sc.fixed_depth.dtype
    n = jax.random.normal(key, (11,), dtype)
    c = sc.calib
    calib = c.replace(
        mu_scale=c.mu_scale * (1.0 + unc.mu_scale * n[0]),
        cam_rot=c.cam_rot + unc.cam_rot * n[1:4],
        cam_pos=c.cam_pos + unc.cam_pos * n[4:7],
        l_scale=c.l_scale * (1.0 + unc.l_scale * n[7:9]),
    )
    dz = 1.0 + unc.depth_scale * n[9]
    fr = jnp.exp(unc.friction_scale * n[10])
    robot = sc.robot.replace(B=sc.robot.B * fr, Tc=sc.robot.Tc * fr)
    return sc.replace(calib=calib, fixed_depth=sc.fixed_depth * dz, observer_z0=sc.observer_z0 * dz, robot=robot)
