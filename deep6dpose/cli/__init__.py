"""The console scripts' shared shape (:mod:`deep6dpose.cli.common`): user errors become one line and exit status 2."""
