"""Training windows exactly as the reference (``wbvima_spec.md`` a.3), as index arithmetic over episodes that are
concatenated step by step.

For an episode of T steps, observation window T_o and action horizon T_a:

* one window per start ``c ∈ [0, T − T_o]`` (``T − T_o + 1`` windows; ``T − 1`` for T_o = 2). The window holds
  observations ``c … c + T_o − 1``; there is never padding on the observation side, none at the episode start;
* for each of its observation steps t, the action chunk ``actions[t : t + T_a]`` (index 0 is the action recorded
  with observation t). Entries past the episode end are padded with **1.0** (in normalised space, the
  reference's ``any_ones_like``) and masked: ``pad_mask[t, j]`` is True for real actions.

An episode shorter than T_o yields no window (the reference asserts instead).
"""

from __future__ import annotations

import numpy as np

ACTION_PAD_VALUE = 1.0


def episode_offsets(lengths: np.ndarray) -> np.ndarray:
    """Start of each episode in the step-concatenated arrays."""
    lengths = np.asarray(lengths, np.int64)
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)


def window_index(lengths: np.ndarray, episodes: np.ndarray, obs_window: int) -> tuple[np.ndarray, np.ndarray]:
    """All windows of the given episodes, as ``(episode id, start step within the episode)``, both (W,) int64,
    ordered by episode (in the order given) then start."""
    lengths = np.asarray(lengths, np.int64)
    episodes = np.asarray(episodes, np.int64)
    counts = np.maximum(lengths[episodes] - obs_window + 1, 0)
    ep = np.repeat(episodes, counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    start = np.arange(int(counts.sum()), dtype=np.int64) - first
    return ep, start


def window_steps(
    ep: np.ndarray,
    start: np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    obs_window: int,
    action_horizon: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global step indices of a batch of windows.

    Returns:
      ``obs`` (B, T_o): the observation steps; ``act`` (B, T_o, T_a): the action step of each chunk entry (clamped
      to the episode's last step where padded); ``mask`` (B, T_o, T_a) bool, True = real action.
    """
    ep = np.asarray(ep, np.int64)
    local = np.asarray(start, np.int64)[:, None] + np.arange(obs_window)  # (B, T_o) step within the episode
    obs = offsets[ep][:, None] + local
    local_act = local[:, :, None] + np.arange(action_horizon)  # (B, T_o, T_a)
    last = (lengths[ep] - 1)[:, None, None]
    mask = local_act <= last
    act = offsets[ep][:, None, None] + np.minimum(local_act, last)
    return obs, act, mask


def gather_actions(actions: np.ndarray, act: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(S, A) normalised actions → (B, T_o, T_a, A) chunks, padded entries set to 1.0."""
    out = actions[act]
    out[~mask] = ACTION_PAD_VALUE
    return out
