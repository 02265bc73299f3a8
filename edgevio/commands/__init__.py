"""One module per CLI verb; each defines `command` (a click.Command). See edgevio/cli.py.

Modules import their heavy dependencies (torch, onnxruntime) inside the command body so
that `edgevio --help` stays fast.
"""
