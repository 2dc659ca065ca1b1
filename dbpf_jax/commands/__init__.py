"""Subcommands of the ``dbpf`` command line (one module each; see dbpf_jax/cli.py).

Subcommand modules must import heavy dependencies (jax, mujoco) inside ``main``, not at module level, so that
``dbpf --help`` stays fast."""
