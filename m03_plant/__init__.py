"""M03 plant: the CasADi physics models (M03 sagittal biped, cable joint bench, real-data rigs),
their parameters, the effect library, C code generation and FMU packaging, and the residual loop.

Knows nothing of CAN.
"""
