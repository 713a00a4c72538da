"""The same closed-loop models written the way a user would without cfc_jax: NumPy
vectorized over the batch, Numba compiled with ``prange``, SciPy ``solve_ivp`` per
combination. Each is checked against cfc_jax before its time counts."""
