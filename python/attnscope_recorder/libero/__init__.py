"""LIBERO: rollouts of a policy on LIBERO's tasks, recorded as attnscope episode files
(`rollout`). Importing this package imports nothing of LIBERO; each module imports the
LIBERO stack (docs/LIBERO.md) when it runs."""
