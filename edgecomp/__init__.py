"""edgecomp: absolute-accuracy compensation for industrial robots.

The distribution ships three packages: :mod:`runtime` (kinematics, model
contract, daemon; numpy + onnxruntime), :mod:`drivers` (CAN, Modbus TCP) and
:mod:`trainer` (identification, residual models, export; scipy, torch).
This package holds only the command line.
"""

__version__ = "0.1.0"
