"""The BOP toolkit's part that this project needs, in NumPy: the format (`bop_format`), dataset
I/O (`bop`), results files (`bop_results`), pose errors (`metrics`) and BOP19 scoring (`bop19`).
Imports only `core`."""
