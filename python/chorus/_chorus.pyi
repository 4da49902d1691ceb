"""Type stubs of the native module ``chorus._chorus`` (built from ``python/src/lib.rs``)."""

from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

def list_envs() -> Dict[str, List[str]]:
    """Every environment and its presets, ``{name: [preset, ...]}``, default preset first, in
    ``chorus env list`` order."""

def spec(name: str, preset: Optional[str] = None, **config: Any) -> Dict[str, Any]:
    """Sizes and metadata of ``name``/``preset`` with configuration overrides: ``name``,
    ``n_agents``, ``obs_dims``, ``obs_stride``, ``n_actions``, ``state_dim``, ``max_steps``,
    ``per_agent_rewards``, ``action_names``. Raises ``ValueError`` as the constructors do."""

def check_config(name: str, preset: Optional[str] = None, **config: Any) -> None:
    """Raises the ``ValueError`` (with the CLI's message) that building ``name``/``preset`` with
    ``config`` would raise; returns ``None`` when the configuration is valid."""

class ParallelCore:
    """One environment driven through PettingZoo's dictionaries; used by
    :class:`chorus.ParallelEnv`, not meant to be used directly."""

    def __init__(
        self, name: str, preset: Optional[str] = None, config: Optional[Mapping[str, Any]] = None
    ) -> None: ...
    @property
    def agent_names(self) -> List[str]: ...
    @property
    def spec(self) -> Dict[str, Any]: ...
    @property
    def oracle_vocab(self) -> Optional[List[str]]: ...
    @property
    def live(self) -> bool: ...
    def reset(
        self, seed: Optional[int] = None, state: Optional[Mapping[str, Any]] = None
    ) -> Tuple[Dict[str, npt.NDArray[np.float32]], Dict[str, Dict[str, Any]]]: ...
    def step(
        self, actions: Mapping[str, int]
    ) -> Tuple[
        Dict[str, npt.NDArray[np.float32]],
        Dict[str, float],
        Dict[str, bool],
        Dict[str, bool],
        Dict[str, Dict[str, Any]],
    ]: ...
    def state(self) -> npt.NDArray[np.float32]: ...
    def state_json(self) -> str: ...
    def render(self) -> npt.NDArray[np.uint8]: ...

_Actions = Union[npt.NDArray[np.integer], List[List[int]]]

class VecEnv:
    """``n_envs`` copies of one environment stepped together (Chorus' batched runner).

    ``obs`` ``[n_envs, n_agents, obs_dim]`` float32, ``final_obs`` (same shape), ``rewards``
    ``[n_envs, n_agents]`` float32, ``team_reward`` ``[n_envs]`` float32, ``terminated`` and
    ``truncated`` ``[n_envs]`` bool, ``episode_return`` ``[n_envs]`` float32 and
    ``episode_len`` ``[n_envs]`` uint32 are read-only NumPy views of the runner's own buffers:
    no copy is made and every ``step``/``reset`` overwrites them in place, so ``.copy()`` what
    must outlive the next step. A copy whose episode ends in a step is reset at once: ``obs``
    then holds its new episode's first observation and ``final_obs`` the last one of the
    episode that ended. Agents with smaller observations (the speaker of
    ``simple_speaker_listener``) have zero-padded rows. The GIL is released while stepping;
    results are identical for any ``threads``.
    """

    def __init__(
        self,
        name: str,
        n_envs: int,
        preset: Optional[str] = None,
        threads: int = 1,
        **config: Any,
    ) -> None: ...
    @property
    def n_envs(self) -> int: ...
    @property
    def n_agents(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def threads(self) -> int: ...
    @property
    def spec(self) -> Dict[str, Any]: ...
    def reset(self, seed: Optional[int] = None) -> npt.NDArray[np.float32]:
        """Starts a fresh episode in every copy (copy ``b`` seeded from the ``b``-th split of
        ``Rng(seed)``; ``None`` draws a seed) and returns ``obs``."""
    def step(
        self, actions: _Actions
    ) -> Tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
    ]:
        """Steps every copy with integer ``actions`` ``[n_envs, n_agents]`` and returns the
        views ``(obs, rewards, terminated, truncated)``."""
    @property
    def obs(self) -> npt.NDArray[np.float32]: ...
    @property
    def final_obs(self) -> npt.NDArray[np.float32]: ...
    @property
    def rewards(self) -> npt.NDArray[np.float32]: ...
    @property
    def team_reward(self) -> npt.NDArray[np.float32]: ...
    @property
    def terminated(self) -> npt.NDArray[np.bool_]: ...
    @property
    def truncated(self) -> npt.NDArray[np.bool_]: ...
    @property
    def episode_return(self) -> npt.NDArray[np.float32]: ...
    @property
    def episode_len(self) -> npt.NDArray[np.uint32]: ...
    def state(self) -> npt.NDArray[np.float32]:
        """Global states ``[n_envs, state_dim]`` (a new array)."""
