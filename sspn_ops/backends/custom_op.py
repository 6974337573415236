"""One description of each op and one helper that registers a backend's kernels for it.

Both ops, ``dilated_propagate`` and ``deformable_propagate``, have the same shape: five tensor
inputs (x, affinity, a third one, sparse, sparse_weight; the third is confidence or offset), a
few options, and a backend that supplies two plain functions,

    forward(*tensors, *options, save_states) -> (out (B,C,H,W), states, or None or (0,) unless saved)
        (tensors contiguous, x not empty, iterations >= 1)
    backward(grad_out, *tensors, states, *options, sparse_grads)
        -> gradients of the five tensors, None for an absent input's; the two sparse
           gradients may be skipped (None, or computed anyway) when sparse_grads is False.
           Only the registered backward op turns a None into a (0,) tensor (its schema
           returns tensors): the eager path allocates no placeholders for absent gradients.

:func:`register` turns such a pair into two callable paths that run the same functions:

- the **traced path**: the ``torch.library`` custom ops ``sspn_ops::<op>_<backend>`` and
  ``..._backward`` with fake kernels and ``register_autograd``, for ``torch.compile``,
  ``torch.export``, ``make_fx`` and ``torch.library.opcheck``;
- the **eager path**: a plain ``torch.autograd.Function`` (or, when no gradient is needed, the
  forward function itself). The custom-op dispatcher costs ~50-100 µs a call on top of the
  kernels (its autograd wrapper, a redispatch and a dynamo-disable wrapper whose first call
  imports ``torch._dynamo``, ~2.5 s), which is most of what a small or GPU call costs.

:meth:`BackendOps.run` takes the traced path whenever something is tracing (dynamo, a
dispatch mode such as fake tensors or functionalisation, functorch transforms, or tensor
subclasses) and the eager path otherwise. Both call the same kernel functions with the same
arguments, so their results are bit-identical (tests/test_fast_path.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from ..spec import reference
from ..spec.contract import check_like

NATIVE_DTYPES = (torch.float32, torch.float64)
_PLAIN_TENSORS = (Tensor, torch.nn.Parameter)


@dataclass(frozen=True)
class OpSpec:
    """What the two ops have in common, written once per op.

    ``tensors`` names the five tensor inputs, ``optional`` says which may be None, ``options``
    is the schema text of the non-tensor options in call order, ``states_shape`` gives the
    saved-state buffer's shape from x's shape and the options, and ``reference`` runs the op's
    pure-PyTorch reference on (tensors, options), differentiable by autograd.
    """

    name: str
    tensors: tuple[str, ...]
    optional: tuple[bool, ...]
    options: str
    states_shape: Callable[[torch.Size, tuple], tuple]
    reference: Callable[[tuple, tuple], Tensor]

    def forward_schema(self) -> str:
        ts = ", ".join(f"Tensor{'?' if o else ''} {n}" for n, o in zip(self.tensors, self.optional))
        return f"({ts}, {self.options}, bool save_states) -> (Tensor, Tensor)"

    def backward_schema(self) -> str:
        ts = ", ".join(f"Tensor{'?' if o else ''} {n}" for n, o in zip(self.tensors, self.optional))
        outs = ", ".join("Tensor" for _ in self.tensors)
        return f"(Tensor grad_out, {ts}, Tensor states, {self.options}, bool sparse_grads) -> ({outs})"


def _iterations(options: tuple) -> int:
    return options[2]  # both ops: kernel_size, dilation, iterations, ...


def _dilated_reference(tensors: tuple, options: tuple) -> Tensor:
    kernel_size, dilation, iterations, center, padding, inject = options
    return reference.propagate_unchecked(
        *tensors,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        center=center,
        padding=padding,
        inject=inject,
    )


def _deformable_reference(tensors: tuple, options: tuple) -> Tensor:
    kernel_size, dilation, iterations, inject = options
    return reference.deformable_unchecked(
        *tensors, kernel_size=kernel_size, dilation=dilation, iterations=iterations, inject=inject
    )


DILATED = OpSpec(
    name="dilated_propagate",
    tensors=("x", "affinity", "confidence", "sparse", "sparse_weight"),
    optional=(False, False, True, True, True),
    options="int kernel_size, int dilation, int iterations, str center, str padding, str inject",
    # states[t]: the state step t reads
    states_shape=lambda shape, options: (_iterations(options), *shape),
    reference=_dilated_reference,
)

DEFORMABLE = OpSpec(
    name="deformable_propagate",
    tensors=("x", "affinity", "offset", "sparse", "sparse_weight"),
    optional=(False, False, False, True, True),
    options="int kernel_size, int dilation, int iterations, str inject",
    # states[0][t]: the input of step t (after a before-blend), states[1][t]: its output
    states_shape=lambda shape, options: (2, _iterations(options), *shape),
    reference=_deformable_reference,
)

SPARSE = (3, 4)  # positions of sparse and sparse_weight among the tensors


def tracing(x: Tensor) -> bool:
    """Whether a call must go through the registered custom ops: under dynamo (compile,
    export), a dispatch mode (fake tensors, functionalisation, make_fx), a functorch transform,
    or with a tensor subclass. Each test is a flag read (~0.1 µs)."""
    return (
        torch.compiler.is_compiling()
        or torch._C._len_torch_dispatch_stack() > 0
        or type(x) not in _PLAIN_TENSORS
        or torch._C._are_functorch_transforms_active()
    )


def differentiable_grads(
    spec: OpSpec, grad_out: Tensor, tensors: Sequence[Optional[Tensor]], options: tuple, needs: Sequence[bool]
) -> list[Optional[Tensor]]:
    """The op's gradients as a differentiable function of its inputs and ``grad_out``: autograd
    through the reference's steps with ``create_graph``. A backward that is itself differentiated
    (``create_graph=True``: gradient penalties, Hessian-vector products, gradgradcheck) takes
    this instead of the backend's kernel, whose result autograd cannot see into; on any backend
    and device, at the reference's cost. Returns one gradient (or None) per tensor."""
    wanted = [i for i, (t, need) in enumerate(zip(tensors, needs)) if need and t is not None]
    with torch.enable_grad():
        out = spec.reference(tuple(tensors), options)
        grads = torch.autograd.grad(out, [tensors[i] for i in wanted], grad_out, create_graph=True, allow_unused=True)
    result: list[Optional[Tensor]] = [None] * len(tensors)
    for i, g in zip(wanted, grads):
        result[i] = torch.zeros_like(tensors[i]) if g is None else g
    return result


class _Eager(torch.autograd.Function):
    """The eager path with autograd: the backend's own forward and backward, no dispatcher."""

    @staticmethod
    def forward(ctx, ops: "BackendOps", options: tuple, *tensors: Optional[Tensor]) -> Tensor:
        out, states = ops.forward_kernel(tensors, options, True)
        ctx.ops, ctx.options = ops, options
        ctx.save_for_backward(*tensors, states)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        *tensors, states = ctx.saved_tensors
        needs = ctx.needs_input_grad[2:]
        if torch.is_grad_enabled():  # create_graph=True: this backward will be differentiated
            return (None, None, *differentiable_grads(ctx.ops.spec, grad_out, tensors, ctx.options, needs))
        sparse_grads = bool(needs[SPARSE[0]] or needs[SPARSE[1]])
        grads = ctx.ops.backward_kernel(grad_out, *tensors, states, *ctx.options, sparse_grads)
        return (None, None, *(g if need and t is not None else None for g, t, need in zip(grads, tensors, needs)))


@dataclass
class BackendOps:
    """One backend's kernels for one op: the plain functions and their registered custom ops."""

    spec: OpSpec
    forward_impl: Callable
    backward_impl: Callable
    forward: object  # the registered custom ops (torch.ops.sspn_ops.<op>_<backend>)
    backward: object

    def forward_kernel(self, tensors: Sequence[Optional[Tensor]], options: tuple, save_states: bool) -> tuple:
        """The forward both paths run: the backend's forward on contiguous tensors. Nothing
        propagates on an empty input or with no iterations: the output is a copy of x, without a
        kernel."""
        x = tensors[0]
        if x.numel() == 0 or _iterations(options) == 0:
            states = x.new_empty(self.spec.states_shape(x.shape, options)) if save_states else None
            return x.clone(memory_format=torch.contiguous_format), states
        return self.forward_impl(*contiguous(tensors), *options, save_states)

    def backward_kernel(self, grad_out: Tensor, *args) -> tuple:
        """The backward both paths run, on contiguous tensors: recomputes the states when the
        forward saved none. Where nothing propagated (an empty input, no iterations) x's
        gradient is grad_out and the others are zero, without a kernel. An absent input's
        gradient, and the sparse ones without sparse_grads, are None."""
        n = len(self.spec.tensors)
        tensors, states, rest = args[:n], args[n], args[n + 1 :]
        options, sparse_grads = rest[:-1], rest[-1]
        x = tensors[0]
        if x.numel() == 0 or _iterations(options) == 0:
            grads = [
                grad_out.clone(memory_format=torch.contiguous_format),
                *(None if t is None else zeros_c(t) for t in tensors[1:]),
            ]
        else:
            if states is None or states.numel() == 0:
                # The forward ran without saving (under no_grad, or the op called directly).
                _, states = self.forward_kernel(tensors, options, True)
            grad_out, states = grad_out.contiguous(), states.contiguous()
            grads = list(self.backward_impl(grad_out, *contiguous(tensors), states, *options, sparse_grads))
        if not sparse_grads:
            for i in SPARSE:
                grads[i] = None  # a backend may have computed them anyway (the C++ kernels)
        return tuple(grads)

    def run(self, tensors: Sequence[Optional[Tensor]], options: tuple, path: Optional[str] = None) -> Tensor:
        """Runs the op on checked arguments: half precision computed in float32 and cast back,
        states saved only when a gradient will be asked for, the custom ops only when tracing
        (``path="custom-op"`` or ``"eager"`` forces one, for benchmarks)."""
        x = tensors[0]
        if x.dtype not in NATIVE_DTYPES:
            tensors = [t if t is None else t.to(torch.float32) for t in tensors]
        needs_grad = False
        if torch.is_grad_enabled():
            for t in tensors:
                if t is not None and t.requires_grad:
                    needs_grad = True
                    break
        if path == "custom-op" or (path is None and tracing(x)):  # tracing() is looked up per call: tests patch it
            out, _ = self.forward(*tensors, *options, needs_grad)
        elif needs_grad:
            out = _Eager.apply(self, options, *tensors)
        else:
            out, _ = self.forward_kernel(tensors, options, False)  # states: None or empty, unused
        return out if out.dtype is x.dtype else out.to(x.dtype)


def register(
    spec: OpSpec, backend: str, forward_impl: Callable, backward_impl: Callable, check: Callable, device_types=None
) -> BackendOps:
    """Registers ``sspn_ops::<spec.name>_<backend>`` and its ``_backward`` from the two plain
    functions and returns both paths. ``check(tensors, options)`` is the op's argument
    contract: the registered ops run it (they can be called directly, bypassing the public
    function); the eager path does not, its caller has already checked."""
    n = len(spec.tensors)
    name = f"sspn_ops::{spec.name}_{backend}"

    ops_holder: list[BackendOps] = []  # the ops run BackendOps' functions, so a patched one serves both paths

    def forward_op(*args):
        check(args[:n], args[n:-1])
        out, states = ops_holder[0].forward_kernel(args[:n], args[n:-1], args[-1])
        return out, states if states is not None else out.new_empty(0)

    def forward_fake(*args):
        x, options, save_states = args[0], args[n:-1], args[-1]
        states = x.new_empty(spec.states_shape(x.shape, options)) if save_states else x.new_empty(0)
        return x.new_empty(x.shape), states

    fwd = torch.library.custom_op(
        name, forward_op, mutates_args=(), device_types=device_types, schema=spec.forward_schema()
    )
    fwd.register_fake(forward_fake)

    def backward_op(grad_out, *args):
        tensors, states, options = args[:n], args[n], args[n + 1 : -1]
        check(tensors, options)
        x = tensors[0]
        check_like("grad_out", grad_out, x, tuple(x.shape))
        if states.numel():
            check_like("states", states, x, spec.states_shape(x.shape, options))
        # The schema returns tensors: a fresh (0,) one for each absent gradient.
        return tuple(x.new_empty(0) if g is None else g for g in ops_holder[0].backward_kernel(grad_out, *args))

    def backward_fake(grad_out, *args):
        tensors, sparse_grads = args[:n], args[-1]
        x = tensors[0]
        grads = [x.new_empty(0) if t is None else t.new_empty(t.shape) for t in tensors]
        if not sparse_grads:
            for i in SPARSE:
                grads[i] = x.new_empty(0)
        return tuple(grads)

    bwd = torch.library.custom_op(
        f"{name}_backward", backward_op, mutates_args=(), device_types=device_types, schema=spec.backward_schema()
    )
    bwd.register_fake(backward_fake)

    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*inputs[:n], output[1])
        ctx.options = tuple(inputs[n:-1])
        ctx.mark_non_differentiable(output[1])

    def autograd_backward(ctx, grad_out, _grad_states):
        *tensors, states = ctx.saved_tensors
        needs = ctx.needs_input_grad
        if torch.is_grad_enabled():  # create_graph=True (differentiable_grads)
            grads = differentiable_grads(spec, grad_out, tensors, ctx.options, needs[:n])
            return (*grads, *(None for _ in range(len(ctx.options) + 1)))
        sparse_grads = bool(needs[SPARSE[0]] or needs[SPARSE[1]])
        grads = bwd(grad_out, *tensors, states, *ctx.options, sparse_grads)
        return (
            *(
                None if t is None or (i in SPARSE and not sparse_grads) else g
                for i, (g, t) in enumerate(zip(grads, tensors))
            ),
            *(None for _ in range(len(ctx.options) + 1)),
        )

    torch.library.register_autograd(name, autograd_backward, setup_context=setup_context)
    ops = BackendOps(spec, forward_impl, backward_impl, fwd, bwd)
    ops_holder.append(ops)
    return ops


def empty_c(t: Tensor) -> Tensor:
    """An uninitialised tensor of t's shape, dtype and device, in C order. The kernels write
    flat C-ordered buffers; ``torch.empty_like(t)`` would keep t's strides (channels_last, a
    transposed view), so every output and gradient a backend allocates comes from here."""
    if t.is_contiguous():  # (empty_like's memory-format argument alone costs 0.3 µs a call)
        return torch.empty_like(t)
    return torch.empty_like(t, memory_format=torch.contiguous_format)


def zeros_c(t: Tensor) -> Tensor:
    """:func:`empty_c`, zero-filled."""
    return torch.zeros_like(t, memory_format=torch.contiguous_format)


def empty_like_or_none(t: Optional[Tensor]) -> Optional[Tensor]:
    return None if t is None else empty_c(t)


def contiguous(tensors: Sequence[Optional[Tensor]]) -> list:
    """The tensors in C order (the kernels index flat buffers), None kept (a list comprehension:
    a generator into tuple() costs twice as much on a small call)."""
    return [None if t is None else t.contiguous() for t in tensors]


def address(t: Optional[Tensor]) -> int:
    """A tensor's buffer address for the kernels' raw entry points and graph keys: 0 when absent."""
    return 0 if t is None else t.data_ptr()


def addresses(*tensors: Optional[Tensor]) -> tuple:
    """:func:`address` of each tensor, as one tuple (a call's graph key, or the address list of
    a raw entry point): one comprehension, not a Python call per tensor."""
    return tuple([0 if t is None else t.data_ptr() for t in tensors])
