"""Datasets: the shared feature layout, the atomic writer, one module per source format, scripted experts."""
