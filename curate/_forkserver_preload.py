"""Imported only by multiprocessing's forkserver (TaskPool puts it in the preload list): the forkserver
and the workers it forks die with the curate process (curate.parent_death)."""

from .parent_death import arm_in_forkserver

arm_in_forkserver()
