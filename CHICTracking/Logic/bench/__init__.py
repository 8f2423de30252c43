"""Benchmarks that print the figures docs/benchmarks.md quotes: accuracy against the CRLB, the Z-frame real
images, network latency, DICOM intake. Imports everything below it but ``cli`` and ``mrml``."""
