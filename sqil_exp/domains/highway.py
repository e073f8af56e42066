"""Driving on highway-env, in the shape of CARLA's NoCrash benchmark.

A condition is two letters, town then weather, each ``t`` (train) or ``n`` (new): ``tt``, ``tn``,
``nt``, ``nn``. The town is the road (lane count and geometry: the train town a gently winding
highway, the new town one with another lane count that winds more tightly); the weather is the look
of the image (the grey conversion's colour weights, contrast, brightness and sensor noise). As NoCrash
trains on four weathers and tests on two others, each side is a list of weathers and an episode
plays weather ``seed mod len(list)``, so demonstrations and evaluations cycle through them.

The ego is steered by continuous (acceleration, steering) in [-1, 1]. A *navigator*, an IDM + MOBIL
twin of the ego placed at the ego's state every step, gives the high-level command (keep lane /
change left / change right) that CILRS reads, as CARLA's route planner does, and its own
(acceleration, steering) is the expert's action for the demonstrations.

An episode is a fixed-length route: it succeeds when the ego covers ``route_length`` metres with no
collision and without leaving the road; the driving score is 100 x route completion x infraction
penalty (0.60 per vehicle collision, 0.65 per road departure, as CARLA's leaderboard weighs
collisions with vehicles and with static objects).
"""
from __future__ import annotations

import struct
from typing import Any

import gymnasium as gym
import numpy as np

KEEP, LEFT, RIGHT = 0, 1, 2
COMMANDS = ("keep", "left", "right")
COLLISION_PENALTY, OFFROAD_PENALTY = 0.60, 0.65
ACC_RANGE, STEER_RANGE = 5.0, np.pi / 4   # highway-env ContinuousAction's defaults: [-1, 1] maps onto these


_FLOATS, _BOUNDS = (float, np.float64), (int, float, np.float64)
_PAIR = struct.Struct("dd")


def scalar_clip(a, a_min, a_max):
    """``np.clip`` for one float between two numbers, by numpy's own rule for floats (``a_min`` where ``a``
    is below it, then ``a_max`` where that is above it: a NaN and a zero's sign kept), as an ``np.float64``;
    anything else (arrays, integers, a NaN bound) goes to ``np.clip``. highway-env's vehicles clip Python
    floats ~460 times an env step, and numpy's dispatch makes each call ~8 us, a seventh of the step."""
    if type(a) in _FLOATS and type(a_min) in _BOUNDS and type(a_max) in _BOUNDS and a_min == a_min and a_max == a_max:
        m = a_min if a < a_min else a
        return np.float64(a_max if m > a_max else m)
    return np.clip(a, a_min, a_max)


def use_scalar_clip(on: bool = True) -> None:
    """Make highway-env's vehicle modules (IDM / MOBIL behaviour, the lane controller) call
    :func:`scalar_clip` for ``np.clip``, or numpy's again: their ``np`` becomes a copy of numpy's
    namespace with that one function replaced. Process-wide; the env sets it at each reset from its
    config's ``scalar_clip`` (default on), and ``tests/test_highway.py`` plays both ways."""
    import types

    from highway_env.vehicle import behavior, controller

    fast = getattr(use_scalar_clip, "namespace", None)
    if fast is None:
        fast = types.ModuleType(np.__name__, np.__doc__)
        fast.__dict__.update(vars(np))
        fast.__getattr__ = lambda name: getattr(np, name)       # numpy's lazily loaded names
        fast.clip = scalar_clip
        use_scalar_clip.namespace = fast
    for module in (behavior, controller):
        module.np = fast if on else np


def _road_env_class():
    """highway-v0 whose road is built from ``config['town']`` (straight or winding lanes)."""
    from highway_env.envs.highway_env import HighwayEnv
    from highway_env.road.lane import LineType, SineLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork

    class Remembered:
        """A lane that remembers the local coordinates of the positions it was asked about, and the world
        positions of the lane coordinates it was asked about.

        highway-env finds each vehicle's neighbours by projecting every other vehicle onto the lane
        (``Road.neighbour_vehicles``), so one simulation step asks a lane the same ~30 positions some
        ~30 times over: a third of a step. The projection is a pure function of the position's bits,
        so the remembered value is the computed one (``tests/test_highway.py`` plays both)."""

        def local_coordinates(self, position):
            memo = self.__dict__.setdefault("_memo", {})
            key = position.tobytes() if isinstance(position, np.ndarray) else tuple(position)
            hit = memo.get(key)
            if hit is None:
                if len(memo) >= 4096:
                    memo.clear()
                hit = memo[key] = super().local_coordinates(position)
            return hit

        def position(self, longitudinal, lateral):
            """The world position at lane coordinates, remembered too: the camera draws each lane's
            stripes at the same coordinates frame after frame (~240 a frame). A copy, as callers may
            move the array they get (a vehicle placed on the lane keeps it as its position)."""
            try:
                key = _PAIR.pack(longitudinal, lateral)       # the bits: -0.0 is not 0.0 here
            except (struct.error, TypeError):                 # not two numbers: computed as asked
                return super().position(longitudinal, lateral)
            memo = self.__dict__.setdefault("_positions", {})
            hit = memo.get(key)
            if hit is None:
                if len(memo) >= 4096:
                    memo.clear()
                hit = memo[key] = super().position(longitudinal, lateral)
            return hit.copy()

    class FastSineLane(Remembered, SineLane):
        pass

    class FastStraightLane(Remembered, StraightLane):
        pass

    class TownRoad(Road):
        """highway-env's road with two of a simulation step's repeated computations done once; every
        decision is the one ``Road`` makes (``tests/test_highway.py`` plays both ways, bit for bit).

        - ``precheck``: ``Road.step`` checks every pair of vehicles for a collision (~30 vehicles: ~450
          pairs a simulation step), and each check begins with a spherical pre-check: no collision can
          happen when the centres are further apart than the half diagonals plus the first one's travel
          in ``dt``, and such a pair's check returns with no effect. Here that distance is computed for
          every pair in one array, and the checks of the other pairs run in ``Road.step``'s order, each
          with its own pre-check. A pair is skipped only beyond a margin of 1 um, far above the rounding
          by which the array's distance can differ from the check's.
        - ``share_projections``: ``Road.neighbour_vehicles`` projects every vehicle onto the lane asked
          about and keeps those on it (within 1 m), once for each of the ~70 calls of a step (each
          vehicle's IDM and MOBIL, the navigator's twin). Here that list is made once per lane and set
          of vehicles between two moves, with the same functions, and each call picks its front and
          rear vehicle from it with ``Road``'s comparisons, in its order.
        """

        MARGIN = 1e-6   # metres

        def __init__(self, *args, precheck: bool = True, share_projections: bool = True, **kwargs):
            super().__init__(*args, **kwargs)
            self.precheck, self.share_projections = precheck, share_projections
            self._on_lanes: dict = {}

        def step(self, dt: float) -> None:
            try:
                if self.precheck:
                    self._prechecked_step(dt)
                else:
                    super().step(dt)
            finally:
                self._on_lanes = {}      # the vehicles moved: the lanes' lists are made anew

        def _prechecked_step(self, dt: float) -> None:
            for vehicle in self.vehicles:
                vehicle.step(dt)
            movers, things = self.vehicles, self.vehicles + self.objects   # each vehicle's others: things[i + 1:]
            if len(things) < 2:
                return
            pos = np.array([t.position for t in things], dtype=float)
            half = np.array([t.diagonal for t in things], dtype=float) / 2
            reach = half[:len(movers), None] + half[None, :] + np.array([v.speed for v in movers])[:, None] * dt
            gap = np.sqrt(((pos[None, :, :] - pos[:len(movers), None, :]) ** 2).sum(-1))
            near = gap <= reach + self.MARGIN
            for i, vehicle in enumerate(movers):
                for j in np.flatnonzero(near[i, i + 1:]):
                    vehicle.handle_collisions(things[i + 1 + j], dt)

        def neighbour_vehicles(self, vehicle, lane_index=None):
            if not self.share_projections or self.neighbour_vehicles_connected_lanes:
                return super().neighbour_vehicles(vehicle, lane_index)
            lane_index = lane_index or vehicle.lane_index
            if not lane_index:
                return None, None
            lane = self.network.get_lane(lane_index)
            s = lane.local_coordinates(vehicle.position)[0]
            s_front = s_rear = v_front = v_rear = None
            for v, s_v in self._on_lane(lane):
                if v is vehicle:
                    continue
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, v
            return v_front, v_rear

        def _on_lane(self, lane) -> list:
            """(vehicle or object, its longitudinal coordinate) of each one on ``lane`` (1 m margin), in
            the road's order; made once per lane and set of vehicles (the navigator swaps its twin in)."""
            from highway_env.vehicle.objects import Landmark

            things = self.vehicles + self.objects
            key = (id(lane), *map(id, things))
            hit = self._on_lanes.get(key)
            if hit is None:
                hit = []
                for v in things:
                    if isinstance(v, Landmark):
                        continue
                    s_v, lat_v = lane.local_coordinates(v.position)
                    if lane.on_lane(v.position, s_v, lat_v, margin=1):
                        hit.append((v, s_v))
                self._on_lanes[key] = hit
            return hit

    class TownHighwayEnv(HighwayEnv):
        def _create_road(self) -> None:
            use_scalar_clip(self.config.get("scalar_clip", True))
            town = self.config["town"]
            n, width, length = town["lanes"], StraightLane.DEFAULT_WIDTH, 10_000.0
            net = RoadNetwork()
            for i in range(n):
                lines = [LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
                         LineType.CONTINUOUS_LINE if i == n - 1 else LineType.NONE]
                start, end = np.array([0.0, i * width]), np.array([length, i * width])
                sine, straight = (FastSineLane, FastStraightLane) if self.config.get("remember_lanes", True) else (
                    SineLane, StraightLane)
                if town["amplitude"] > 0:
                    lane = sine(start, end, town["amplitude"], 2 * np.pi / town["wavelength"], 0.0,
                                line_types=lines, speed_limit=30)
                else:
                    lane = straight(start, end, line_types=lines, speed_limit=30)
                net.add_lane("0", "1", lane)
            self.road = TownRoad(network=net, np_random=self.np_random, record_history=False,
                                 precheck=self.config.get("precheck_collisions", True),
                                 share_projections=self.config.get("share_projections", True))

    return TownHighwayEnv


class Navigator:
    """An IDM + MOBIL twin of the ego: the command it would take and the action it would apply."""

    def __init__(self, env, target_speed: float, dt: float, tau_heading: float = 0.2, tau_lateral: float = 0.6,
                 max_heading: float = np.pi / 4):
        from highway_env.vehicle.behavior import IDMVehicle

        ego = env.vehicle
        self.env, self.dt, self.max_heading = env, dt, max_heading
        self.twin = twin = IDMVehicle(env.road, ego.position.copy(), ego.heading, ego.speed,
                                      target_lane_index=ego.lane_index, target_speed=target_speed)
        # the lateral controller's gains, as highway-env's ControlledVehicle derives them from its time constants
        twin.TAU_HEADING, twin.TAU_LATERAL = tau_heading, tau_lateral
        twin.KP_HEADING, twin.KP_LATERAL, twin.TAU_PURSUIT = 1 / tau_heading, 1 / tau_lateral, 0.5 * tau_heading

    def decide(self) -> tuple[int, np.ndarray]:
        ego, twin, road = self.env.vehicle, self.twin, self.env.road
        twin.position, twin.heading, twin.speed = ego.position.copy(), ego.heading, ego.speed
        twin.on_state_update()
        twin.timer += self.dt
        i = road.vehicles.index(ego)
        road.vehicles[i] = twin          # the twin sees the traffic as the ego would, not the ego itself
        try:
            twin.follow_road()
            twin.change_lane_policy()
            steering = self._steering(twin.target_lane_index)
            front, rear = road.neighbour_vehicles(twin, twin.lane_index)
            acc = twin.acceleration(ego_vehicle=twin, front_vehicle=front, rear_vehicle=rear)
        finally:
            road.vehicles[i] = ego
        d = twin.target_lane_index[2] - twin.lane_index[2]
        command = KEEP if d == 0 else (LEFT if d < 0 else RIGHT)
        action = np.clip([acc / ACC_RANGE, steering / STEER_RANGE], -1, 1).astype(np.float32)
        return command, action

    def _steering(self, lane_index) -> float:
        """highway-env's ``ControlledVehicle.steering_control`` (lateral offset -> heading reference ->
        heading rate -> steering), with the heading reference's offset to the lane capped at
        ``max_heading`` (highway-env: pi / 4): a lane change then turns no further than that, while
        small offsets are still corrected at the full lateral gain."""
        from highway_env import utils

        t = self.twin
        lane = t.road.network.get_lane(lane_index)
        s, lateral = lane.local_coordinates(t.position)
        lane_heading = lane.heading_at(s + t.speed * t.TAU_PURSUIT)
        heading_command = np.arcsin(np.clip(-t.KP_LATERAL * lateral / utils.not_zero(t.speed), -1, 1))
        heading_ref = lane_heading + np.clip(heading_command, -self.max_heading, self.max_heading)
        heading_rate = t.KP_HEADING * utils.wrap_to_pi(heading_ref - t.heading)
        slip = np.arcsin(np.clip(t.LENGTH / 2 / utils.not_zero(t.speed) * heading_rate, -1, 1))
        return float(np.clip(np.arctan(2 * np.tan(slip)), -t.MAX_STEERING_ANGLE, t.MAX_STEERING_ANGLE))


class HighwayDriving(gym.Env):
    """One NoCrash-style condition; observations ``{image (stack, W, H) uint8, speed (1,), command ()}``."""

    def __init__(self, cfg: Any, condition: str = "tt", seed: int | None = None):
        if len(condition) != 2 or set(condition) - {"t", "n"}:
            raise ValueError(f"highway condition {condition!r}: two letters town+weather from t/n "
                             "(tt, tn, nt, nn)")
        self.cfg, self.condition = cfg, condition
        self.towns = [cfg.train_town, *getattr(cfg, "train_towns", [])] if condition[0] == "t" else [cfg.new_town]
        town = self.towns[0]
        self.weathers = list(cfg.train_weathers if condition[1] == "t" else cfg.new_weathers)
        self.weather_index, self.town_index = 0, 0
        config = {
            "observation": {"type": "GrayscaleObservation", "observation_shape": tuple(cfg.image),
                            "stack_size": cfg.stack, "weights": list(self.weather.grey_weights),
                            "scaling": cfg.scaling},
            "action": {"type": "ContinuousAction"},
            "lanes_count": town.lanes, "vehicles_count": cfg.vehicles, "vehicles_density": cfg.density,
            "policy_frequency": cfg.policy_frequency, "simulation_frequency": cfg.simulation_frequency,
            "duration": cfg.max_steps / cfg.policy_frequency + 1, "offroad_terminal": True,
            "offscreen_rendering": True,
            "town": {"lanes": town.lanes, "amplitude": town.amplitude, "wavelength": town.wavelength},
        }
        self._env = _road_env_class()(config=config, render_mode="rgb_array")
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (cfg.stack, *cfg.image), np.uint8),
            "speed": gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
            "command": gym.spaces.Discrete(3)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._noise = np.random.default_rng(seed)
        self.expert_action: np.ndarray | None = None

    @property
    def weather(self):
        return self.weathers[self.weather_index]

    # ---------------------------------------------------------------- observation
    def _look(self, frames: np.ndarray) -> np.ndarray:
        w = self.weather
        img = (frames.astype(np.float32) - 127.5) * w.contrast + 127.5 + w.brightness
        if w.noise_std > 0:
            img = img + self._noise.normal(0.0, w.noise_std, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _obs(self, frames: np.ndarray) -> dict:
        command, self.expert_action = self._navigator.decide()
        self._command = command
        return {"image": self._look(frames), "speed": np.array([self._env.vehicle.speed], np.float32),
                "command": np.int64(command)}

    def _progress(self) -> float:
        ego = self._env.vehicle
        return float(ego.lane.local_coordinates(ego.position)[0]) - self._s0

    # ---------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._noise = np.random.default_rng(seed + 7_919)
            self.weather_index = seed % len(self.weathers)
            self._env.config["observation"]["weights"] = list(self.weather.grey_weights)  # read by reset
            self.town_index = (seed // len(self.weathers)) % len(self.towns)
            town = self.towns[self.town_index]
            self._env.config["lanes_count"] = town.lanes                                   # read by reset
            self._env.config["town"] = {"lanes": town.lanes, "amplitude": town.amplitude, "wavelength": town.wavelength}
        frames, _ = self._env.reset(seed=seed)
        ego = self._env.vehicle
        self._s0 = float(ego.lane.local_coordinates(ego.position)[0])
        nav = self.cfg.navigator
        self._navigator = Navigator(self._env, self.cfg.target_speed, 1.0 / self.cfg.policy_frequency,
                                    nav.tau_heading, nav.tau_lateral, nav.max_heading)
        self._t = 0
        self._commands = np.zeros(3, int)
        return self._obs(frames), {"condition": self.condition, "weather": self.weather_index, "town": self.town_index}

    def step(self, action):
        frames, reward, term, trunc, info = self._env.step(np.clip(np.asarray(action, np.float32), -1, 1))
        self._t += 1
        ego = self._env.vehicle
        progress = self._progress()
        collided, offroad = bool(ego.crashed), not ego.on_road
        completed = progress >= self.cfg.route_length
        terminated = collided or offroad or completed
        truncated = not terminated and self._t >= self.cfg.max_steps
        obs = self._obs(frames)
        self._commands[self._command] += 1
        info = {"success": completed and not (collided or offroad)}
        if terminated or truncated:
            info["episode_metrics"] = self._episode_metrics(progress, collided, offroad)
        return obs, float(reward), terminated, truncated, info

    def _episode_metrics(self, progress: float, collided: bool, offroad: bool) -> dict:
        rc = float(np.clip(progress / self.cfg.route_length, 0.0, 1.0))
        penalty = COLLISION_PENALTY ** int(collided) * OFFROAD_PENALTY ** int(offroad)
        km = max(progress, 1.0) / 1000.0
        return {"route_completion": 100.0 * rc, "driving_score": 100.0 * rc * penalty,
                "collisions": int(collided), "offroad": int(offroad),
                "infractions_per_km": (int(collided) + int(offroad)) / km, "km": progress / 1000.0,
                "mean_speed": progress / max(self._t / self.cfg.policy_frequency, 1e-9),
                "lane_changes_commanded": int(self._commands[LEFT] + self._commands[RIGHT]),
                "weather": self.weather_index, "town": self.town_index}

    def render(self):
        return self._env.render()


class IdmExpert:
    """The demonstrator: applies the navigator's own action (highway-env's IDM + MOBIL)."""

    def __init__(self, env: HighwayDriving):
        self.env = env

    def act(self, obs: dict) -> np.ndarray:
        return self.env.expert_action


def measure_idm(env_cfg: Any, episodes: int, seed: int = 10_000, condition: str | None = None) -> dict:
    """The expert's own record on a condition, the demonstration one by default (seeds disjoint from demos
    and evaluation)."""
    env = HighwayDriving(env_cfg, condition or env_cfg.demo_condition)
    expert = IdmExpert(env)
    rets, succ, ds = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, info = env.step(expert.act(obs))
            total += r
            done = term or trunc
        rets.append(total)
        succ.append(float(info["success"]))
        ds.append(info["episode_metrics"]["driving_score"])
    return {"expert_return_mean": float(np.mean(rets)), "expert_return_std": float(np.std(rets)),
            "expert_success_rate": float(np.mean(succ)), "expert_driving_score": float(np.mean(ds)),
            "expert_episodes": episodes}


from .base import Domain, Expert, ImageSpec, ObsSpec, register_domain, register_expert  # noqa: E402


@register_domain("highway")
class Highway(Domain):
    """NoCrash's town x weather conditions; stacked grey frames ``image`` (C, H, W), speed and command."""

    def make_env(self, env_cfg, seed=None, condition=None, eval_cfg=None):
        return HighwayDriving(env_cfg, condition or env_cfg.demo_condition, seed=seed)

    def obs_spec(self, env_cfg, keys) -> ObsSpec:
        return ObsSpec((ImageSpec("image", channels_last=False),) if "image" in keys else ())


@register_expert("idm")
class Idm(Expert):
    """The navigator's own action; nothing to train, its record measured on the demo condition."""

    def train(self, cfg, domain, out) -> dict:
        meta = measure_idm(cfg.env, episodes=cfg.expert.eval_episodes)
        for c in getattr(cfg.expert, "conditions", []):
            if c != cfg.env.demo_condition:
                meta |= {f"{k}_{c}": v for k, v in measure_idm(cfg.env, cfg.expert.eval_episodes, condition=c).items()
                         if k in ("expert_success_rate", "expert_driving_score")}
        return meta

    def load(self, cfg, path, env):
        return IdmExpert(env).act
