"""Replays of episodes: a compact file format, a recorder, a browser viewer and CityFlow's logs.

* :mod:`c2t_env.replay.format`: the ``.c2treplay`` file, :class:`ReplayWriter` and
  :class:`ReplayReader`.
* :mod:`c2t_env.replay.record`: :func:`record_episode` runs an env episode and streams it to a
  file.
* :mod:`c2t_env.replay.server`: ``c2t replay serve``, the viewer (``static/``) on 127.0.0.1.
* :mod:`c2t_env.replay.cityflow`: ``c2t replay export --cityflow``, CityFlow's roadnet log and
  replay log, for CityFlow's own frontend.

The ``c2t replay`` command itself is ``recipes/replay.py`` (it records policies from recipe
checkpoints, and the C2T reward's captions and streams); :mod:`c2t_env.replay.cli` holds the
parts that need nothing beyond ``c2t_env``.
"""

from c2t_env.replay.format import SUFFIX, ReplayError, ReplayReader, ReplayWriter

__all__ = ["SUFFIX", "ReplayError", "ReplayReader", "ReplayWriter"]
