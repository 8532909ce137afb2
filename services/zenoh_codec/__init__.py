"""hyloc's decoder for zenoh-cli: `zenoh subscribe -k 'hyloc/**' --decoder hyloc` prints every message summarised.

`summary` holds the pure summaries (tests call them without zenoh-cli); `plugin.decode` is the function
registered under the `zenoh_cli.codecs.decoders` entry point named `hyloc` (pyproject.toml).
"""
