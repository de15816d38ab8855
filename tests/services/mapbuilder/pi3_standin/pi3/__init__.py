"""A stand-in for the official `pi3` package (yyfz/Pi3) with the same import path and I/O contract."""
