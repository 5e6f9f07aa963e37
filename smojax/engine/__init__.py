"""Batched execution: the chunk runner (vmap, devices, compilation cache), the results-folder store and multi-process runs."""
