"""torchmosaic: learn a modular (MOSAIC) manipulation strategy from human demonstrations."""

__version__ = "0.1.0"
