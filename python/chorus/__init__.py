"""Chorus' cooperative multi-agent environments from Python.

Every environment and preset of ``chorus env list`` is available

- as a PettingZoo Parallel environment: :func:`parallel_env`,
- as a PettingZoo AEC environment through PettingZoo's own conversion: :func:`aec_env`,
- as a batch of copies stepped together into NumPy arrays: :class:`VecEnv`.

The environments run in Rust (the ``chorus-env``, ``chorus-mpe``, ``chorus-gridworld`` and
``chorus-zoo`` crates); a step is one call into the native module ``chorus._chorus``.

Errors caused by the caller's input (an unknown environment, preset or configuration key, a bad
configuration value, an action of the wrong type or out of range) raise ``ValueError`` with the
message the ``chorus`` CLI prints for the same input; a missing or unknown agent in an actions
dict raises ``KeyError``.
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, Optional, Tuple

import gymnasium
import numpy as np
from pettingzoo import AECEnv, ParallelEnv as _PettingZooParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from . import _chorus
from ._chorus import VecEnv, check_config, list_envs, spec

__all__ = [
    "ParallelEnv",
    "VecEnv",
    "aec_env",
    "check_config",
    "list_envs",
    "parallel_env",
    "spec",
]

__version__ = "0.1.0"

_RENDER_MODES = ["rgb_array"]


class ParallelEnv(_PettingZooParallelEnv):
    """A Chorus environment behind PettingZoo's Parallel API.

    Build it with :func:`parallel_env`. Observations are float32 arrays of each agent's own
    size, actions are integers of a ``Discrete`` space, rewards are Python floats (per-agent
    rewards where the task has them, else every agent gets the team reward). All agents of a
    Chorus task finish together: after the step that terminates or truncates the episode,
    ``agents`` is empty until the next :meth:`reset`.

    ``infos[agent]`` is ``{}``, except for Predator-Prey, whose oracle (thesis §5.4.1) describes
    each agent's observation: ``{"oracle_tokens": int64 array of max_len + 1 token ids (words,
    EOS = 1, then padding 0), "oracle_text": "Prey North West"}``; ``oracle_vocab`` maps ids to
    words.
    """

    metadata: Dict[str, Any]

    def __init__(
        self,
        name: str,
        preset: Optional[str] = None,
        render_mode: Optional[str] = "rgb_array",
        **config: Any,
    ) -> None:
        if render_mode is not None and render_mode not in _RENDER_MODES:
            raise ValueError(
                f"render_mode must be one of {_RENDER_MODES} or None, got {render_mode!r}"
            )
        self._core = _chorus.ParallelCore(name, preset, config)
        self._spec: Dict[str, Any] = self._core.spec
        self.env_name: str = name
        self.preset: str = preset if preset is not None else list_envs()[name][0]
        self.config: Dict[str, Any] = dict(config)
        self.render_mode: Optional[str] = render_mode
        self.metadata = {
            "name": name,
            "preset": self.preset,
            "render_modes": list(_RENDER_MODES),
            "is_parallelizable": True,
        }
        self.possible_agents: List[str] = list(self._core.agent_names)
        self.agents: List[str] = []
        dims = self._spec["obs_dims"]
        acts = self._spec["n_actions"]
        self.observation_spaces: Dict[str, gymnasium.spaces.Box] = {
            a: gymnasium.spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float32)
            for a, d in zip(self.possible_agents, dims)
        }
        self.action_spaces: Dict[str, gymnasium.spaces.Discrete] = {
            a: gymnasium.spaces.Discrete(n) for a, n in zip(self.possible_agents, acts)
        }
        self.state_space = gymnasium.spaces.Box(
            -np.inf, np.inf, shape=(self._spec["state_dim"],), dtype=np.float32
        )
        self.oracle_vocab: Optional[List[str]] = self._core.oracle_vocab

    @property
    def max_steps(self) -> int:
        """Steps after which an episode is truncated."""
        return self._spec["max_steps"]

    @property
    def spec(self) -> Dict[str, Any]:
        """Sizes and metadata: ``name``, ``n_agents``, ``obs_dims``, ``obs_stride``,
        ``n_actions``, ``state_dim``, ``max_steps``, ``per_agent_rewards``, ``action_names``."""
        return dict(self._spec)

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The agent's observation space (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """The agent's action space (the same object on every call)."""
        return self.action_spaces[agent]

    def reset(
        self, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[Dict[str, np.ndarray], Dict[str, Dict[str, Any]]]:
        """Starts an episode; returns ``(observations, infos)``.

        ``seed`` gives the same episode as ``chorus env rollout --seed SEED``; without it, the
        next seed of the stream the last seed started (a random one if the environment was
        never seeded). ``options={"state": {...}}`` starts from an explicit state in the
        environment's JSON state format (as ``chorus env rollout --state``); other options are
        ignored.
        """
        state = None
        if options is not None and "state" in options:
            state = options["state"]
        self.agents = []  # stays empty if the reset fails (bad seed or state)
        out = self._core.reset(seed, state)
        self.agents = self.possible_agents[:]
        return out

    def step(
        self, actions: Dict[str, int]
    ) -> Tuple[
        Dict[str, np.ndarray],
        Dict[str, float],
        Dict[str, bool],
        Dict[str, bool],
        Dict[str, Dict[str, Any]],
    ]:
        """Steps every agent with ``actions`` (``{agent: int}``, one per live agent); returns
        ``(observations, rewards, terminations, truncations, infos)``."""
        core = self._core
        out = core.step(actions)
        if not core.live:
            self.agents = []
        return out

    def state(self) -> np.ndarray:
        """The global state (``state_space``; the joint observation unless the task defines
        its own), float32."""
        return self._core.state()

    def state_json(self) -> Dict[str, Any]:
        """The full dynamic state in the environment's JSON state format (the one
        ``options={"state": ...}`` and ``chorus env rollout --state`` read)."""
        return json.loads(self._core.state_json())

    def render(self) -> Optional[np.ndarray]:
        """The current state as an RGB ``uint8`` array ``[height, width, 3]`` (``None`` when
        built with ``render_mode=None``)."""
        if self.render_mode is None:
            return None
        return self._core.render()

    def close(self) -> None:
        """Nothing to release (no window, no subprocess)."""

    def __str__(self) -> str:
        return self.env_name

    def __repr__(self) -> str:
        return f"chorus.parallel_env({self.env_name!r}, preset={self.preset!r}, **{self.config!r})"


def parallel_env(
    name: str,
    preset: Optional[str] = None,
    render_mode: Optional[str] = "rgb_array",
    **config: Any,
) -> ParallelEnv:
    """Environment ``name`` with ``preset`` (default: the first one ``chorus env list`` shows)
    as a PettingZoo Parallel environment.

    Keyword arguments other than ``render_mode`` override fields of the preset's configuration
    (as ``chorus env rollout --config '{...}'``); an unknown key raises ``ValueError`` naming it.
    """
    return ParallelEnv(name, preset, render_mode=render_mode, **config)


def aec_env(
    name: str,
    preset: Optional[str] = None,
    render_mode: Optional[str] = "rgb_array",
    **config: Any,
) -> AECEnv:
    """:func:`parallel_env` turned into a PettingZoo AEC environment by PettingZoo's own
    ``parallel_to_aec`` conversion."""
    return parallel_to_aec(parallel_env(name, preset, render_mode=render_mode, **config))
