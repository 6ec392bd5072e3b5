"""One folder per published system, each over the shared layers (see docs/ADDING_A_SYSTEM.md)."""
