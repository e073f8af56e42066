"""Batched calls whose every row has the bits of a batch-1 call (``Policy.act_batch``'s default)."""
from __future__ import annotations


class RowExact:
    """Within it, ``F.linear`` and ``F.conv2d`` on a batch give every row the bits a batch-1 call gives.

    A (B, K) x (K, N) GEMM sums in another order than the matrix-vector product of one row, and
    PyTorch runs a batch-1 3x3 conv on its own im2col kernel but a batch of them on oneDNN, so a
    plain batched call moves actions in the last bit (and with it a chaotic episode). Here a linear
    layer is a ``baddbmm`` of B one-row products against the weight expanded (the batch-1 kernel per
    row; layers under 400 weights, where ``bmm`` runs its own loop, go row by row), and a conv runs
    on the backend its batch-1 call picks (im2col runs each image alone, the same bits either way).
    The rest of an MLP / CILRS forward is elementwise or per-row, exact in a batch.
    """

    def __init__(self):
        from torch.overrides import TorchFunctionMode

        outer = self

        class _Mode(TorchFunctionMode):
            def __torch_function__(self, func, types, args=(), kwargs=None):
                return outer._dispatch(func, args, kwargs or {})

        self._mode = _Mode()

    def __enter__(self):
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        return self._mode.__exit__(*exc)

    @staticmethod
    def _dispatch(func, args, kwargs):
        import torch
        import torch.nn.functional as F

        x = args[0] if args else None
        if func is F.linear and x.dim() == 2 and x.shape[0] > 1:
            w = args[1]
            b = args[2] if len(args) > 2 else kwargs.get("bias")
            n, k = w.shape
            if n * k < 400:
                return torch.cat([F.linear(x[i:i + 1], w, b) for i in range(len(x))])
            wt = w.t().expand(len(x), k, n)
            if b is None:
                return torch.bmm(x[:, None], wt).squeeze(1)
            return torch.baddbmm(b.expand(len(x), 1, n), x[:, None], wt).squeeze(1)
        if func is F.conv2d and x.dim() == 4 and x.shape[0] > 1:
            full = dict(zip(("weight", "bias", "stride", "padding", "dilation", "groups"), args[1:]), **kwargs)
            w, bias = full["weight"], full.get("bias")
            stride, padding, dilation, groups = (full.get(k, d) for k, d in
                                                 (("stride", 1), ("padding", 0), ("dilation", 1), ("groups", 1)))
            if not isinstance(padding, str):
                pair = lambda v: list(v) if isinstance(v, (tuple, list)) else [v, v]   # noqa: E731
                sel = lambda t: torch._C._select_conv_backend(t, w, bias, pair(stride), pair(padding),  # noqa: E731
                                                              pair(dilation), False, [0, 0], groups, None)
                one, many = sel(x[:1]), sel(x)
                if one == many:
                    return func(*args, **kwargs)
                if str(one).endswith("Slow2d"):
                    was = torch._C._get_mkldnn_enabled()
                    torch._C._set_mkldnn_enabled(False)
                    try:
                        if str(sel(x)).endswith("Slow2d"):
                            return func(*args, **kwargs)
                    finally:
                        torch._C._set_mkldnn_enabled(was)
            return torch.cat([func(x[i:i + 1], *args[1:], **kwargs) for i in range(len(x))])
        return func(*args, **kwargs)
