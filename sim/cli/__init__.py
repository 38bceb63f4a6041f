"""The `rdv` command line: every subcommand's parser and what it runs (main.py), and the
reference docs generated from the parsers and the config schema (docgen.py)."""
