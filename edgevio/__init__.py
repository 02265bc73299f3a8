"""edgevio: PyTorch pose-estimation models to verified int8 firmware for STM32N6-class MCUs."""

__version__ = "0.1.0"
