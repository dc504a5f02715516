"""Visualisation of episodes: rerun recordings (``.rrd``) with a default blueprint."""

from __future__ import annotations

from shield_data.viz.rerun_view import ViewError, episode_blueprint, record_episode

__all__ = ["ViewError", "episode_blueprint", "record_episode"]
