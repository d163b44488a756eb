"""tankrig's application: control law, design, identification, IFT, loop, sequencer,
recording and the CLI."""

__version__ = "0.1.0"
