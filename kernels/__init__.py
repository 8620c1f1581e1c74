"""Warp kernels and functions of decafsim, installed as ``decafsim.kernels``.

Only ``@wp.kernel`` and ``@wp.func`` live here (and :func:`forward_only` and :func:`local_kernel`, which register
kernel copies and variants): no allocation, no host logic and no imports of pxr, torch, trimesh or libigl. One small module per concern keeps cold
compiles short. Signatures group parameters as ``# Model:``, ``# State in:``,
``# State out:`` with ``_in`` / ``_out`` suffixes on state arrays.
"""

import types

import warp as wp


def forward_only(module_name: str, *kernels) -> types.SimpleNamespace:
    """Copies of ``kernels`` without adjoints, in a Warp module of their own named ``module_name``.

    Warp compiles a module whole, adjoints included. The solvers launch these copies for models without
    ``requires_grad``, so a cold kernel cache compiles only the forward code there (kernels/xpbd_solve.py:
    2.4 s instead of 9.8 s on the 2-core CPU; benchmarks/bench_cold_start.py). Returns a namespace whose
    attribute ``name`` is the copy of the kernel whose function is ``name``.
    """
    wp.set_module_options({"enable_backward": False}, module=module_name)
    return types.SimpleNamespace(**{k.func.__name__: wp.kernel(k.func, module=module_name, enable_backward=False)
                                    for k in kernels})


def local_kernel(module: str, *, enable_backward: bool):
    """``wp.kernel`` for a kernel defined inside a function that builds variants (``wp.static`` features).

    Registers it in Warp module ``module`` under its own name, as a module-level kernel would be, instead of
    ``builder.<locals>.name``: profiles, generated code and the tests that read them see one name per kernel.
    """

    def register(f):
        f.__qualname__ = f.__name__
        return wp.kernel(f, module=module, enable_backward=enable_backward)

    return register
