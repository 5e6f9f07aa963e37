"""The suite computes in float64, as the CLI does (importing smojax changes no JAX setting), and
keeps no compiled programs between runs (`engine.use_compilation_cache`), unless a test asks."""
import os

import jax

os.environ.setdefault("SMOJAX_XLA_CACHE", "off")
jax.config.update("jax_enable_x64", True)
