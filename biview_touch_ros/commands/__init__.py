"""Commands: one module per ``biview-touch`` subcommand (``commands/<name>.py``, ``-`` -> ``_``), each with
``add_arguments(parser)`` and ``main(args) -> int``: arguments, orchestration, printing, exit codes. The ROS
executables' console scripts (``inference_node``, ``glove_sim_node``, ``bag_player``) are their ``main``.

May import: every floor. Nothing but ``cli.py`` imports it.
"""
