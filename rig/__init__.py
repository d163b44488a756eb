"""tankrig: the application (control law, design, identification, IFT, loop, sequencer, recording, CLI)."""
__version__ = "0.1.0"
