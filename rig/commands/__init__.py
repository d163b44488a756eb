"""The rig subcommands, one module each (loaded lazily by rig.cli)."""
