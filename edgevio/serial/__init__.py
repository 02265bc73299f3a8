"""Serial links to a board or QEMU: transport, the validation protocol, validation."""
