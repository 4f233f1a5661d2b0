"""FMI 2.0 FMUs as plants: import with FMPy, a co-simulation master, export with pythonfmu."""
