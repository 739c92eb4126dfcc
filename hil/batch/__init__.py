"""Many runs at once on Dask: sweep specs, the engine, results files and plots."""
