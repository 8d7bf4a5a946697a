"""Pieces of the compensator's ONNX graph, built with ``onnx.helper``.

- :mod:`.builder` -- a small graph builder (nodes, de-duplicated constants, node count);
- :mod:`.kinematics` -- forward kinematics and the geometric Jacobian, from the
  link coefficients of :mod:`runtime.kinematics` (one definition of the maths);
- :mod:`.specs` -- validation of the residual-model spec dictionaries (gpr / elm / mlp);
- :mod:`.residuals` -- the graph of each spec;
- :mod:`.solve` -- the small SPD solve of the step (3×3 adjugate, else unrolled Gauss-Jordan);
- :mod:`.compensation` -- the unrolled chord-Newton iteration and the BPNN joint-map inverse.

The public entry point is :func:`trainer.export.export_compensator`.
"""
