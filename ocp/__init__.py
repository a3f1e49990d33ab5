"""kinopt OCP layer: direct-collocation transcription and minimum-time refinement with CasADi/IPOPT.

Imports ``core``; never ``service``.
"""
