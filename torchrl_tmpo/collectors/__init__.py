"""Collectors that emit trajectory groups (tree and grouped collectors land in later releases)."""

from torchrl_tmpo.data.trajectory_groups import independent_groups

__all__ = ["independent_groups"]
