"""Costs from the rewards of gymnasium's MuJoCo environments (minus the reward, whose state terms
gymnasium computes after the step: on x_1 … x_{T-1}, its action term on u_0 … u_{T-2}), and the task
``gpskit train gym:ID`` builds; docs/gym.md, "Cost: the env's reward"."""

from __future__ import annotations

import json
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from gpskit._checks import check_integer
from gpskit.costs import ActionCost, Cost, DistanceCost, StateQuadraticCost


def _after(T: int) -> np.ndarray:
    """Weights of a reward's state terms: on x_1 … x_{T-1}."""
    return np.r_[0.0, np.ones(T - 1)]


def _before(T: int) -> np.ndarray:
    """Weights of a reward's action term: on u_0 … u_{T-2} (the last action is not applied)."""
    return np.r_[np.ones(T - 1), 0.0]


def _weight(env, name: str) -> float:
    return float(getattr(env.unwrapped, name))


def _reacher(env, T: int, smooth: float):
    dist = DistanceCost([8, 9], target=np.zeros(2), weight=_weight(env, "_reward_dist_weight"),
                        smooth=smooth, ramp=_after(T), dX=10)
    ctrl = ActionCost(2.0 * _weight(env, "_reward_control_weight"), ramp=_before(T))
    return dist + ctrl, reacher_distance, True


def reacher_distance(o: np.ndarray) -> float:
    """Reacher-v5: the fingertip's distance to the target."""
    return float(np.linalg.norm(o[8:10]))


TIP, OBJECT, GOAL = [14, 15, 16], [17, 18, 19], [20, 21, 22]


def _pusher(env, T: int, smooth: float):
    near = DistanceCost(OBJECT, b=TIP, weight=_weight(env, "_reward_near_weight"), smooth=smooth, ramp=_after(T), dX=23)
    dist = DistanceCost(OBJECT, b=GOAL, weight=_weight(env, "_reward_dist_weight"), smooth=smooth,
                        ramp=_after(T), dX=23)
    ctrl = ActionCost(2.0 * _weight(env, "_reward_control_weight"), ramp=_before(T))
    return near + dist + ctrl, pusher_distance, True


def pusher_distance(o: np.ndarray) -> float:
    """Pusher-v5: the object's distance to the goal in the table's plane."""
    return float(np.linalg.norm(o[17:19] - o[20:22]))


def _inverted_pendulum(env, T: int, smooth: float):
    # ½ xᵀQx = (cart/rail)² + (angle/0.2)² + 0.01 (velocities)². The reward ignores the cart, but
    # a cart at the end of its rail (the slider's range) knocks the pole over. The angle term is
    # below 1 while the pole is up (|angle| <= 0.2) and above 1 once it has fallen.
    m = env.unwrapped.model
    rail = float(np.max(np.abs(m.jnt_range[m.joint("slider").id])))
    Q = np.diag([2.0 / rail ** 2, 2.0 / 0.2 ** 2, 0.02, 0.02])
    state = StateQuadraticCost(Q, np.zeros(4), ramp=_after(T))
    return state + ActionCost(0.02, ramp=_before(T)), pendulum_angle, False


def pendulum_angle(o: np.ndarray) -> float:
    """InvertedPendulum-v5: the pole's final |angle| (the env terminates beyond 0.2)."""
    return float(abs(o[1]))


#: env id -> builder(env, T, smooth) -> (cost, metric of the final observation, exact).
#: ``exact``: the cost is minus the reward (True), or a surrogate of it (False).
REWARD_COSTS: dict[str, Callable] = {
    "Reacher-v5": _reacher,
    "Pusher-v5": _pusher,
    "InvertedPendulum-v5": _inverted_pendulum,
}


def reward_cost(env, T: int, smooth: float = 0.0) -> tuple[Cost, Callable[[np.ndarray], float], bool]:
    """(cost, metric, exact) for a made gymnasium env with a known reward (:data:`REWARD_COSTS`)."""
    env_id = getattr(getattr(env, "spec", None), "id", None)
    if env_id not in REWARD_COSTS:
        raise ValueError(f"task: no cost is known for the reward of {env_id!r} (known: "
                         f"{', '.join(sorted(REWARD_COSTS))}); give GymTask a cost from Python")
    return REWARD_COSTS[env_id](env, T, smooth)


# ------------------------------------------------------------------------------ the CLI's task
def parse_seeds(text: str, what: str = "gym.seeds") -> tuple[int, ...]:
    """'101,102' -> (101, 102): distinct integers >= 0."""
    try:
        seeds = tuple(int(s) for s in str(text).split(","))
    except ValueError:
        raise ValueError(f"{what}: expected comma-separated integers >= 0 (e.g. 101,102), got {text!r}") from None
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"{what}: expected distinct integers >= 0, got {text!r}")
    return seeds


def parse_kwargs(text: str, what: str = "gym.kwargs") -> dict[str, Any]:
    """'{"frame_skip": 2}' -> {'frame_skip': 2}; '' -> {}."""
    if not str(text).strip():
        return {}
    try:
        kw = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{what}: expected a JSON object of gymnasium.make keyword arguments "
                         f"(e.g. '{{\"reward_control_weight\": 0.5}}'), got {text!r} ({err.msg})") from None
    if not isinstance(kw, dict):
        raise ValueError(f"{what}: expected a JSON object, got {text!r}")
    return kw


def _check_reward_weights(env, env_id: str) -> None:
    """Refuse reward weights (``env.unwrapped._reward_*_weight``, set by ``gymnasium.make``'s
    keyword arguments) that are not finite numbers, naming the keyword."""
    for name in sorted(vars(env.unwrapped)):
        if name.startswith("_reward_") and name.endswith("_weight"):
            v = getattr(env.unwrapped, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise ValueError(f"gym.kwargs: {name[1:]} of {env_id} must be a finite number, got {v!r}")


def make_gym_task(env_id: str, seeds: Sequence[int] = (0,), env_kwargs: Mapping[str, Any] | None = None,
                  steps: int = 0, smooth: float = 0.0, terminate: str = "restart"):
    """The task of ``gpskit train gym:ENV_ID``: :class:`~gpskit.tasks.gym_task.GymTask` on
    ``gymnasium.make(env_id, **env_kwargs)`` with the reward-derived cost, one condition per reset
    seed, ``steps`` env steps per episode (0: the env's ``max_episode_steps``), and the actuated
    joints' observation indices where the observation holds them (for ``--init pd``/``lqr``).
    Errors name the option that caused them."""
    import gymnasium as gym

    from gpskit.tasks.gym_task import GymTask

    kw = dict(env_kwargs or {})
    if kw.get("render_mode") not in (None, "rgb_array"):    # gpskit renders itself; "human" needs a display
        raise ValueError(f"gym.kwargs: render_mode {kw['render_mode']!r}: expected null or \"rgb_array\"")
    try:
        env = gym.make(env_id, **kw)
    except gym.error.Error as err:
        raise ValueError(f"task: gymnasium cannot make {env_id!r}: {str(err).splitlines()[0]}") from None
    except Exception as err:    # what the env's constructor raises on a keyword or its value
        raise ValueError(f"gym.kwargs: {env_id} does not take {kw}: {type(err).__name__}: "
                         f"{(str(err).splitlines() or [''])[0]}") from None
    try:
        check_integer(f"gym.kwargs: frame_skip of {env_id}", getattr(env.unwrapped, "frame_skip", 1), 1)
        limit = steps or getattr(env.spec, "max_episode_steps", None)
        if limit is None:
            raise ValueError(f"gym.steps: {env_id} has no max_episode_steps; give the steps per episode")
        T = int(limit) + 1
        _check_reward_weights(env, env_id)
        cost, metric, _ = reward_cost(env, T, smooth)
        task = GymTask(env, cost, seeds=seeds, T=T, metric=metric, name=f"gym:{env_id}", terminate=terminate)
    except BaseException:
        env.close()
        raise
    task.env_kwargs = dict(env_kwargs or {})
    try:
        task.q_index, task.qdot_index = task.find_joints()
    except ValueError as err:
        task.joints_missing = str(err)
    return task
