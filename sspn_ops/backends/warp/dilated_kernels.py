"""NVIDIA Warp kernels of dilated propagation (the same maths as csrc/propagate/).

One thread per pixel, all channels in the thread. Arrays are flat (1-D views of contiguous
NCHW tensors) indexed with 32-bit offsets: Warp's 4-D indexing computes a 64-bit byte offset
from four strides on every access, which the neighbour loops do two dozen times per pixel.
Kernels are built per (float type, kernel size, padding) on first use, never at import, and
Warp's kernel cache keeps the compiled modules across processes. Notation as in
csrc/propagate/forward.cpp: S_t the state step t reads, w_n the weight of neighbour n (affinity times
the confidence at the neighbour), w_c the centre weight.

Flags are ints (0/1): Warp kernels take no Python bools. Absent optional inputs are passed as
1-element dummies with their flag 0. States and gradients of several steps live in one flat
buffer of batch-major slots: slot s of batch b starts at ((s*B + b)*C)*H*W.
"""
# No "from __future__ import annotations": Warp reads the kernel and function annotations as
# objects, and those of functions defined in kernels() refer to its local dtype.

import functools
from typing import Any

import warp as wp

BLOCK = 256  # threads per block of every launch (the launch bounds below assume it)


@wp.func
def pixel_of(tid: int, H: int, W: int):
    """Batch index, index within the plane, row and column of flat pixel `tid` of a (B,H,W) grid."""
    P = H * W
    b = tid // P
    rem = tid - b * P
    r = rem // W
    return b, rem, r, rem - r * W


@wp.func
def window_pos(n: int, kk: int) -> int:
    """Window position of neighbour n (row-major, centre skipped)."""
    p = n
    if n >= kk // 2:
        p = n + 1
    return p


@wp.func
def clampi(v: int, n: int) -> int:
    return wp.clamp(v, 0, n - 1)


@wp.func
def sources_lo(j: int, off: int, n: int, zeros: int) -> int:
    """First source index i with (clamped) i + off == j; see sources_of in csrc/propagate/backward.cpp."""
    lo = j - off
    if zeros == 0 and j == 0:
        lo = 0
    return wp.max(lo, 0)


@wp.func
def sources_hi(j: int, off: int, n: int, zeros: int) -> int:
    hi = j - off
    if zeros == 0 and j == n - 1:
        hi = n - 1
    return wp.min(hi, n - 1)


# Launch bounds cap the registers so that enough warps are resident to hide the latency of
# the gathers: Warp's default (no bound) let nvcc take 126 registers for the forward step, 25%
# occupancy, and the step ran at 15% of the memory bandwidth (Nsight Compute, H100). The
# grid-stride loop is dropped (one pixel per thread) and neighbour loops up to k=7 unrolled.
OPTIONS = dict(module="unique", enable_backward=False, grid_stride=False, module_options={"max_unroll": 64})
KERNEL = wp.kernel(launch_bounds=(BLOCK, 4), **OPTIONS)  # <= 64 registers
HEAVY_KERNEL = wp.kernel(launch_bounds=(BLOCK, 2), **OPTIONS)  # <= 128: per-pixel accumulators


@functools.lru_cache(maxsize=None)
def array_gathers(dtype) -> tuple:
    """The ``gather`` and ``gather_q`` of :func:`pixel_funcs` for flat arrays: the value of a
    plane starting at ``base`` at in-image row r, column c (the confidence's index times
    ``mul``, 0 when it is absent and a 1-element stand-in is passed; gr0, gc0 unused)."""

    @wp.func
    def gather(S: wp.array(dtype=dtype), base: int, r: int, c: int, W: int, gr0: int, gc0: int) -> dtype:
        return S[base + r * W + c]

    @wp.func
    def gather_q(conf: wp.array(dtype=dtype), base: int, mul: int, r: int, c: int, W: int, gr0: int, gc0: int) -> dtype:
        return conf[(base + r * W + c) * mul]

    return gather, gather_q


@functools.lru_cache(maxsize=None)
def pixel_funcs(dtype, k: int, zeros: int, gather, gather_q) -> tuple:
    """``forward_value`` and ``backward_value``: the maths of one pixel of a forward step and of a
    backward step, written once for every kernel that runs them. ``gather(S, base, r, c, W, gr0,
    gc0)`` and ``gather_q(Q, base, mul, r, c, W, gr0, gc0)`` read the state (or incoming gradient)
    and the confidence at an in-image row and column: from flat arrays (:func:`array_gathers`,
    the one-step kernels here) or from a block's staged tile (dilated_tile_kernels.py, whose
    tile position (0, 0) is image position (gr0, gc0)). The pixel's own (r, col) may lie
    outside the image in a staged tile's halo, where the result is never used: every other
    index is clamped into the image first."""
    kk = k * k
    NB = kk - 1
    half = k // 2
    centre = kk // 2

    @wp.func
    def forward_value(
        S: Any,
        s_base: int,
        Q: Any,
        q_base: int,
        aff: wp.array(dtype=dtype),
        a_base: int,
        x0: wp.array(dtype=dtype),
        xi: int,
        r: int,
        col: int,
        H: int,
        W: int,
        d: int,
        derived: int,
        current: int,
        has_conf: int,
        gr0: int,
        gc0: int,
    ) -> dtype:
        # wc * y + sum_n w_n S(nb_n), w_n = a_n q(nb_n), before any blend; a_base = the
        # affinity's index of this pixel in channel 0, xi = x0's.
        P = H * W
        zero = dtype(0.0)
        one = dtype(1.0)
        wsum = zero
        acc = zero
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            cr = clampi(rr, H)
            ccl = clampi(cc, W)
            a = aff[a_base + (n + (1 - derived) * (p - n)) * P]
            q = gather_q(Q, q_base, has_conf, cr, ccl, W, gr0, gc0)
            v = gather(S, s_base, cr, ccl, W, gr0, gc0)
            if wp.static(zeros != 0):
                v = wp.where(inside, v, zero)
                # Outside with zero padding: no value; the weight stays unless the
                # confidence (zero there) removes it.
                q = wp.where(inside, q, zero)
            w = wp.where(has_conf != 0, a * q, a)
            wsum += w
            acc += w * v
        # Branches every thread takes alike: only the planes needed are read (a derived centre
        # may come with no affinity channel at all, kernel_size 1).
        wc = one - wsum
        if derived == 0:
            wc = aff[a_base + centre * P]
        y = zero
        if current != 0:
            y = gather(S, s_base, r, col, W, gr0, gc0)
        else:
            y = x0[xi]
        return wc * y + acc

    @wp.func
    def backward_value(
        G: Any,
        g_base: int,
        aff: wp.array(dtype=dtype),
        a_b: int,
        sw: wp.array(dtype=dtype),
        sw_b: int,
        blend: int,
        conf: wp.array(dtype=dtype),
        wcp: wp.array(dtype=dtype),
        bp: int,
        rem: int,
        r: int,
        col: int,
        H: int,
        W: int,
        d: int,
        derived: int,
        current: int,
        has_conf: int,
        gr0: int,
        gc0: int,
    ) -> dtype:
        # dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c(j) h(j),
        # h = (1-sw) dL/dS_{t+1} when the step blends. a_b = b*K*P, bp = b*P, sw_b = bp*blend
        # (no blend: sparse_weight may be a dummy), rem = this pixel's clamped index.
        P = H * W
        zero = dtype(0.0)
        one = dtype(1.0)
        total = zero
        for n in range(NB):
            p = window_pos(n, kk)
            dy = (p // k - half) * d
            dx = (p % k - half) * d
            a_ch = n + (1 - derived) * (p - n)
            if wp.static(zeros != 0):
                # One source pixel per neighbour with zero padding.
                ri = r - dy
                ci = col - dx
                inside = ri >= 0 and ri < H and ci >= 0 and ci < W
                cr = clampi(ri, H)
                cc = clampi(ci, W)
                src = cr * W + cc
                h = gather(G, g_base, cr, cc, W, gr0, gc0)
                s = sw[(sw_b + src) * blend]
                h = wp.where(blend != 0, (one - s) * h, h)
                total += wp.where(inside, aff[a_b + a_ch * P + src] * h, zero)
            else:
                for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                    for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                        src = ri * W + ci
                        h = gather(G, g_base, ri, ci, W, gr0, gc0)
                        if blend != 0:
                            h = (one - sw[sw_b + src]) * h
                        total += aff[a_b + a_ch * P + src] * h
        q = conf[(bp + rem) * has_conf]
        v = wp.where(has_conf != 0, q * total, total)
        h = gather(G, g_base, r, col, W, gr0, gc0)
        s = sw[(sw_b + rem) * blend]
        h = wp.where(blend != 0, (one - s) * h, h)
        return wp.where(current != 0, v + wcp[bp + rem] * h, v)

    return forward_value, backward_value


@functools.lru_cache(maxsize=None)
def kernels(dtype, k: int, zeros: int) -> dict:
    """The kernels for one float type, kernel size and padding, built once.

    The kernel size and the padding are compile-time constants of the generated code (closure
    variables become constants in Warp): the neighbour loop is unrolled and the border logic
    of the other padding vanishes. The other options are uniform runtime flags, which cost a
    branch that every thread takes alike; making them constants too multiplied the modules to
    build (48 configurations) for no measurable gain on an H100.
    """
    return {**forward_kernels(dtype, k, zeros), **backward_kernels(dtype, k, zeros)}


@functools.lru_cache(maxsize=None)
def forward_kernels(dtype, k: int, zeros: int) -> dict:
    """A step of the forward (``forward_step``) and the blend before the first (``blend``)."""
    gather, gather_q = array_gathers(dtype)
    forward_value, _ = pixel_funcs(dtype, k, zeros, gather, gather_q)

    @KERNEL
    def blend(
        x: wp.array(dtype=dtype),
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        out: wp.array(dtype=dtype),
        C: int,
        H: int,
        W: int,
    ):
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        w = sw[b * P + rem]
        for ch in range(C):
            i = (b * C + ch) * P + rem
            out[i] = w * sparse[i] + (dtype(1.0) - w) * x[i]

    @KERNEL
    def forward_step(
        S: wp.array(dtype=dtype),
        s_slot: int,
        x0: wp.array(dtype=dtype),
        aff: wp.array(dtype=dtype),
        conf: wp.array(dtype=dtype),
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        out: wp.array(dtype=dtype),
        o_slot: int,
        B: int,
        C: int,
        H: int,
        W: int,
        K: int,
        d: int,
        do_blend: int,
        derived: int,
        current: int,
        has_conf: int,
    ):
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        # Branch-free: every load uses an in-image (clamped) index and is issued whatever the
        # flags, so that the two dozen loads of a pixel are in flight together; masks select.
        P = H * W
        s_base = (s_slot * B + b) * C * P
        o_base = (o_slot * B + b) * C * P
        a_base = b * K * P + rem
        one = dtype(1.0)
        wsw = dtype(0.0)
        if do_blend != 0:
            wsw = sw[b * P + rem]
        for ch in range(C):
            xi = (b * C + ch) * P + rem
            v = forward_value(
                S, s_base + ch * P, conf, b * P, aff, a_base, x0, xi, r, col, H, W, d, derived, current, has_conf, 0, 0
            )
            if do_blend != 0:
                v = wsw * sparse[xi] + (one - wsw) * v
            out[o_base + ch * P + rem] = v

    return {"blend": blend, "forward_step": forward_step}


@functools.lru_cache(maxsize=None)
def backward_kernels(dtype, k: int, zeros: int) -> dict:
    """The backward: the centre weights, one gather step per forward step (``backward_step``),
    the sweep over all steps that sums the parameter gradients (``accumulate``), and the
    confidence's gradient and its product into the affinity's (``confidence_grad``,
    ``apply_confidence``)."""
    kk = k * k
    NB = kk - 1
    half = k // 2
    centre = kk // 2
    vecN = wp.types.vector(length=NB, dtype=dtype)
    ivecN = wp.types.vector(length=NB, dtype=wp.int32)
    _, backward_value = pixel_funcs(dtype, k, zeros, *array_gathers(dtype))

    @KERNEL
    def centre_weight(
        aff: wp.array(dtype=dtype),
        conf: wp.array(dtype=dtype),
        wc_out: wp.array(dtype=dtype),
        H: int,
        W: int,
        K: int,
        d: int,
        derived: int,
        has_conf: int,
    ):
        P = H * W
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        a_base = b * K * P + rem
        if derived == 0:
            wc_out[b * P + rem] = aff[a_base + centre * P]
            return
        wsum = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            a = aff[a_base + n * P]
            q = conf[(b * P + clampi(rr, H) * W + clampi(cc, W)) * has_conf]
            if wp.static(zeros != 0):
                q = wp.where(inside, q, dtype(0.0))
            wsum += wp.where(has_conf != 0, a * q, a)
        wc_out[b * P + rem] = dtype(1.0) - wsum

    @KERNEL
    def backward_step(
        gin: wp.array(dtype=dtype),
        gin_slot: int,
        wcp: wp.array(dtype=dtype),
        aff: wp.array(dtype=dtype),
        conf: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        gout: wp.array(dtype=dtype),
        gout_slot: int,
        B: int,
        C: int,
        H: int,
        W: int,
        K: int,
        d: int,
        do_blend: int,
        derived: int,
        current: int,
        has_conf: int,
    ):
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        P = H * W
        g_base = (gin_slot * B + b) * C * P
        for ch in range(C):
            gout[(gout_slot * B + b) * C * P + ch * P + rem] = backward_value(
                gin,
                g_base + ch * P,
                aff,
                b * K * P,
                sw,
                b * P * do_blend,
                do_blend,
                conf,
                wcp,
                b * P,
                rem,
                r,
                col,
                H,
                W,
                d,
                derived,
                current,
                has_conf,
                0,
                0,
            )

    @HEAVY_KERNEL
    def accumulate(
        states: wp.array(dtype=dtype),
        hist: wp.array(dtype=dtype),
        grad_out: wp.array(dtype=dtype),
        x: wp.array(dtype=dtype),
        aff: wp.array(dtype=dtype),
        conf: wp.array(dtype=dtype),
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        wcp: wp.array(dtype=dtype),
        grad_x: wp.array(dtype=dtype),
        grad_aff: wp.array(dtype=dtype),
        grad_sparse: wp.array(dtype=dtype),
        grad_sw: wp.array(dtype=dtype),
        T: int,
        B: int,
        C: int,
        H: int,
        W: int,
        K: int,
        d: int,
        has_sparse: int,
        sparse_grads: int,
        inject_after: int,
        derived: int,
        current: int,
        has_conf: int,
    ):
        # Per pixel i, over all steps and channels, in one sweep (steps outer, neighbours
        # unrolled inside, so that a step's loads are independent and in flight together):
        # G_n = sum h_t S_t(nb_n), G_c = sum h_t Y_t, with h_t = (1-sw) dL/dS_{t+1} on blending
        # steps; grad_sparse, grad_sparse_weight (x'_t recomputed from the same loads), the
        # initial-centre and pre-blend terms of grad_x; grad_affinity = E_n q_n with
        # E_n = G_n - G_c (derived centre). hist slot t holds dL/dS_{t+1} for t < T-1 and
        # grad_out dL/dS_T; states slot t S_t.
        P = H * W
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        zero = dtype(0.0)
        one = dtype(1.0)
        a_base = b * K * P + rem
        w_s = zero
        if has_sparse != 0:
            w_s = sw[b * P + rem]
        wc = wcp[b * P + rem]
        # The weights and neighbour indices of this pixel, the same at every step.
        # nbs[n] is the (clamped) neighbour index, made negative (-1 - index) where zero
        # padding puts the neighbour outside the image: its value is then 0.
        wn = vecN()
        nbs = ivecN()
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            nb = clampi(rr, H) * W + clampi(cc, W)
            a = aff[a_base + (n + (1 - derived) * (p - n)) * P]
            q = conf[(b * P + nb) * has_conf]
            if wp.static(zeros != 0):
                q = wp.where(inside, q, zero)
                nb = wp.where(inside, nb, -1 - nb)
            nbs[n] = nb
            wn[n] = wp.where(has_conf != 0, a * q, a)
        G = vecN()
        gc = zero
        pre_blend = has_sparse != 0 and inject_after == 0
        gw = zero
        for ch in range(C):
            gs = zero
            g0 = zero
            xi = (b * C + ch) * P + rem
            xv = x[xi]
            sp = sparse[xi * has_sparse]
            for t in range(T):
                blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
                base = ((t * B + b) * C + ch) * P
                g = zero
                if t + 1 == T:  # uniform across threads: no divergence
                    g = grad_out[xi]
                else:
                    g = hist[base + rem]
                h = wp.where(blend_t, (one - w_s) * g, g)
                y = wp.where(current != 0, states[base + rem], xv)
                gc += h * y
                xp = wc * y
                for n in range(NB):
                    nb = nbs[n]
                    s = states[base + wp.max(nb, -1 - nb)]
                    if wp.static(zeros != 0):
                        s = wp.where(nb >= 0, s, zero)
                    G[n] = G[n] + h * s
                    xp += wn[n] * s
                g0 += wc * h
                if blend_t:
                    gs += w_s * g
                    gw += (sp - xp) * g
            gS0 = grad_x[xi]
            gx = gS0
            if pre_blend:
                gs += w_s * gS0
                gw += (sp - xv) * gS0
                gx = (one - w_s) * gS0
            grad_x[xi] = wp.where(current == 0, gx + g0, gx)
            if sparse_grads != 0:
                grad_sparse[xi] = gs
        if sparse_grads != 0:
            grad_sw[b * P + rem] = gw
        if derived == 0:
            grad_aff[a_base + centre * P] = gc
        # grad_affinity_n = E_n q_n; with a confidence, E_n is stored here unscaled, because
        # confidence_grad needs it at other pixels, and apply_confidence multiplies afterwards
        # (no separate E buffer: 8 planes less at the peak).
        for n in range(NB):
            p = window_pos(n, kk)
            grad_aff[a_base + (n + (1 - derived) * (p - n)) * P] = wp.where(derived != 0, G[n] - gc, G[n])

    @KERNEL
    def confidence_grad(
        aff: wp.array(dtype=dtype),
        E: wp.array(dtype=dtype),
        grad_conf: wp.array(dtype=dtype),
        H: int,
        W: int,
        K: int,
        d: int,
        derived: int,
    ):
        # dL/dq(j) = sum_n sum_{i reads j via n} a_n(i) E_n(i); E is laid out as the affinity
        # (the unscaled grad_affinity accumulate wrote).
        P = H * W
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        total = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            dy = (p // k - half) * d
            dx = (p % k - half) * d
            a_ch = n + (1 - derived) * (p - n)
            if wp.static(zeros != 0):
                ri = r - dy
                ci = col - dx
                inside = ri >= 0 and ri < H and ci >= 0 and ci < W
                src = (b * K + a_ch) * P + clampi(ri, H) * W + clampi(ci, W)
                total += wp.where(inside, aff[src] * E[src], dtype(0.0))
            else:
                for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                    for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                        src = (b * K + a_ch) * P + ri * W + ci
                        total += aff[src] * E[src]
        grad_conf[b * P + rem] = total

    @KERNEL
    def apply_confidence(
        grad_aff: wp.array(dtype=dtype), conf: wp.array(dtype=dtype), H: int, W: int, K: int, d: int, derived: int
    ):
        # grad_affinity_n(i) = E_n(i) * q(i + off_n), in place (0 outside with zero padding).
        P = H * W
        b, rem, r, col = pixel_of(wp.tid(), H, W)
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            q = conf[b * P + clampi(rr, H) * W + clampi(cc, W)]
            if wp.static(zeros != 0):
                q = wp.where(inside, q, dtype(0.0))
            i = (b * K + n + (1 - derived) * (p - n)) * P + rem
            grad_aff[i] = grad_aff[i] * q

    return {
        "centre_weight": centre_weight,
        "backward_step": backward_step,
        "accumulate": accumulate,
        "confidence_grad": confidence_grad,
        "apply_confidence": apply_confidence,
    }
