"""vdgns: Video-Driven Graph Network-based Simulators (Szewczyk, Louppe, Sabatelli 2024).

Importing the package is cheap; torch and Lightning are imported by the submodules that need them.
"""

__version__ = "0.1.0"
