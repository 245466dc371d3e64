"""Pipeline stages and the command line: `python -m pipeline <stage> --help`."""
