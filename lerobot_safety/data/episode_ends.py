"""Where a training window runs past the end of its episode, and whether the env ended the episode there.

LeRobot's dataset (``LeRobotDataset._get_query_indices``) fills the frames of a window that lie past the end of
its episode with the episode's *last* frame and flags them ``<key>_is_pad``. So at those frames a per-frame
label such as ``observation.terminal`` holds the value of the episode's last frame, whatever the window's
frame skip. This module is the one place that relies on it; ``tests/data/test_episode_ends.py`` fails if
LeRobot pads otherwise.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["ends_of_terminated_episodes"]


def ends_of_terminated_episodes(terminal: Tensor, is_pad: Tensor) -> Tensor:
    """``[B, T]`` True on the first frame past the end of an episode that the env terminated.

    ``terminal [B, T]`` (or ``[B, T, 1]``) is a window of ``observation.terminal`` and ``is_pad [B, T]`` its
    padding flags. A window's first frame is always a real one (LeRobot samples windows from their start), so
    the first pad frame is where the world model's step from the episode's last real frame in the window ends;
    it counts as the end of a terminated episode iff the padded value, the last frame's flag, is set.
    """
    pad = is_pad.bool()
    if terminal.dim() == pad.dim() + 1 and terminal.shape[-1] == 1:
        terminal = terminal.squeeze(-1)
    if terminal.shape != pad.shape:
        raise ValueError(f"terminal flags {tuple(terminal.shape)} do not match the padding flags {tuple(pad.shape)}")
    first_pad = pad.clone()
    first_pad[:, 1:] &= ~pad[:, :-1]
    first_pad[:, 0] = False
    return first_pad & (terminal > 0.5)
