"""The plant and what is designed from it, in NumPy/SciPy float64: the system (2.1)–(2.2), the built-in examples and user plants, the decoupling of Section 3 and the gain synthesis of (4.6)–(4.8)."""
