"""Command-line interface: thin click commands, one module each, heavy imports inside commands."""
