"""The composition layer: the ``flo`` command and the launcher, which know every service (``common/`` knows
none of them)."""
