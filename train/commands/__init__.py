"""The commands of `sp-train` (train/cli.py puts them together): one module per command or family of commands, the
options every command shares (common.py), and how the run commands' options are generated from the run configs
and the registered objectives (run_options.py, help grouped by concern: panels.py)."""
