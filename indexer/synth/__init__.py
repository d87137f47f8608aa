"""Synthetic Bark-Id: physically lit bark photographed in the ArUco marker frame.

`barkid synth OUT --trees N ...` dispatches to `cli`; `main(conf, out)` is the Python entry.
"""

from indexer.synth.dataset import FORMAT, LIGHTS, SynthConf, cli, contact_sheet, main

__all__ = ["FORMAT", "LIGHTS", "SynthConf", "cli", "contact_sheet", "main"]
