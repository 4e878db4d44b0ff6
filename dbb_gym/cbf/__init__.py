"""The filter maths: the CBF rows, the CBF-QP, its compiled kernels and the certificate.

Needs no environment; the engine (:mod:`dbb_gym.engine.shield`) drives it and the wrappers
of :mod:`dbb_gym.safety` shield an environment's actions with it. ``rows`` (eqs. 19-30),
``filter`` (the CBF-QP, eq. 33), ``dense_qp`` / ``compiled_filter`` / ``compiled_rows``
(its solvers and kernels), ``backup`` (the gatekeeper), ``decentralised`` (the rows split
per gripper).
"""
