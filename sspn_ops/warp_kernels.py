"""NVIDIA Warp kernels of dilated propagation (the same maths as csrc/propagate.cpp).

One thread per pixel, all channels in the thread. Kernels are built per float type on first use
(``kernels(wp.float32)``), never at import, and Warp's kernel cache keeps the compiled modules
across processes. Notation as in csrc/propagate.cpp: S_t the state step t reads, w_n the weight
of neighbour n (affinity times the confidence at the neighbour), w_c the centre weight.

Flags are ints (0/1): Warp kernels take no Python bools. Absent optional inputs are passed as
1-element dummies with their flag 0.
"""
from __future__ import annotations

import functools

import warp as wp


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
    """First source index i with (clamped) i + off == j; see sources_of in csrc/propagate.cpp."""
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


@functools.lru_cache(maxsize=None)
def kernels(dtype, k: int, zeros: int) -> dict:
    """The kernels for one float type, kernel size and padding, built once.

    The kernel size and the padding are compile-time constants of the generated code (closure
    variables become constants in Warp): the neighbour loop is unrolled and the border logic
    of the other padding vanishes. The other options are uniform runtime flags, which cost a
    branch that every thread takes alike; making them constants too multiplied the modules to
    build (48 configurations) for no measurable gain. Each (dtype, k, padding) is one module
    per kernel in Warp's kernel cache.
    """
    kk = k * k
    NB = kk - 1

    @wp.kernel(module="unique", enable_backward=False)
    def blend(x: wp.array4d(dtype=dtype), sparse: wp.array4d(dtype=dtype), sw: wp.array4d(dtype=dtype),
              out: wp.array4d(dtype=dtype)):
        b, r, col = wp.tid()
        w = sw[b, 0, r, col]
        for ch in range(x.shape[1]):
            out[b, ch, r, col] = w * sparse[b, ch, r, col] + (dtype(1.0) - w) * x[b, ch, r, col]

    @wp.kernel(module="unique", enable_backward=False)
    def forward_step(S: wp.array4d(dtype=dtype), s_slot: int, x0: wp.array4d(dtype=dtype),
                     aff: wp.array4d(dtype=dtype), conf: wp.array4d(dtype=dtype), sparse: wp.array4d(dtype=dtype),
                     sw: wp.array4d(dtype=dtype), out: wp.array4d(dtype=dtype), o_slot: int, d: int,
                     do_blend: int, derived: int, current: int, has_conf: int):
        # S and out hold states in batch-major slots ([slot*B + b]), so that a chain of steps
        # through the saved-states buffer changes two ints per launch, not two arrays.
        b0, r, col = wp.tid()
        B = aff.shape[0]
        b = b0
        sb = s_slot * B + b0
        H = aff.shape[2]
        W = aff.shape[3]
        for ch in range(x0.shape[1]):
            wsum = dtype(0.0)
            acc = dtype(0.0)
            for n in range(NB):
                p = window_pos(n, kk)
                rr = r + (p // k - k // 2) * d
                cc = col + (p % k - k // 2) * d
                a_ch = n
                if derived == 0:
                    a_ch = p
                a = aff[b, a_ch, r, col]
                inside = rr >= 0 and rr < H and cc >= 0 and cc < W
                if inside or zeros == 0:
                    rs = clampi(rr, H)
                    cs = clampi(cc, W)
                    w = a
                    if has_conf != 0:
                        w = a * conf[b, 0, rs, cs]
                    wsum += w
                    acc += w * S[sb, ch, rs, cs]
                elif has_conf == 0:
                    wsum += a  # outside with zero padding: no value, the weight stays
            wc = dtype(1.0) - wsum
            if derived == 0:
                wc = aff[b, kk // 2, r, col]
            y = x0[b, ch, r, col]
            if current != 0:
                y = S[sb, ch, r, col]
            v = wc * y + acc
            if do_blend != 0:
                w = sw[b, 0, r, col]
                v = w * sparse[b, ch, r, col] + (dtype(1.0) - w) * v
            out[o_slot * B + b, ch, r, col] = v

    @wp.kernel(module="unique", enable_backward=False)
    def centre_weight(aff: wp.array4d(dtype=dtype), conf: wp.array4d(dtype=dtype), wc_out: wp.array4d(dtype=dtype),
                      d: int, derived: int, has_conf: int):
        b, r, col = wp.tid()
        H = aff.shape[2]
        W = aff.shape[3]
        if derived == 0:
            wc_out[b, 0, r, col] = aff[b, kk // 2, r, col]
            return
        wsum = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - k // 2) * d
            cc = col + (p % k - k // 2) * d
            a = aff[b, n, r, col]
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            if has_conf == 0:
                wsum += a
            elif inside or zeros == 0:
                wsum += a * conf[b, 0, clampi(rr, H), clampi(cc, W)]
        wc_out[b, 0, r, col] = dtype(1.0) - wsum

    @wp.kernel(module="unique", enable_backward=False)
    def backward_step(gin: wp.array4d(dtype=dtype), gin_slot: int, wcp: wp.array4d(dtype=dtype),
                      aff: wp.array4d(dtype=dtype), conf: wp.array4d(dtype=dtype), sw: wp.array4d(dtype=dtype),
                      gout: wp.array4d(dtype=dtype), gout_slot: int, d: int, do_blend: int,
                      derived: int, current: int, has_conf: int):
        # dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c(j) h(j),
        # h = (1-sw) dL/dS_{t+1} when step t blends. gin/gout rows are batch-major slots:
        # [slot*B + b] (the history of dL/dS keeps one slot per step).
        b, r, col = wp.tid()
        B = aff.shape[0]
        H = aff.shape[2]
        W = aff.shape[3]
        gi = gin_slot * B + b
        for ch in range(gin.shape[1]):
            total = dtype(0.0)
            for n in range(NB):
                p = window_pos(n, kk)
                dy = (p // k - k // 2) * d
                dx = (p % k - k // 2) * d
                a_ch = n
                if derived == 0:
                    a_ch = p
                if zeros != 0:
                    # One source pixel per neighbour with zero padding.
                    ri = r - dy
                    ci = col - dx
                    if ri >= 0 and ri < H and ci >= 0 and ci < W:
                        h = gin[gi, ch, ri, ci]
                        if do_blend != 0:
                            h = (dtype(1.0) - sw[b, 0, ri, ci]) * h
                        total += aff[b, a_ch, ri, ci] * h
                else:
                    for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                        for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                            h = gin[gi, ch, ri, ci]
                            if do_blend != 0:
                                h = (dtype(1.0) - sw[b, 0, ri, ci]) * h
                            total += aff[b, a_ch, ri, ci] * h
            v = total
            if has_conf != 0:
                v = conf[b, 0, r, col] * total
            if current != 0:
                h = gin[gi, ch, r, col]
                if do_blend != 0:
                    h = (dtype(1.0) - sw[b, 0, r, col]) * h
                v += wcp[b, 0, r, col] * h
            gout[gout_slot * B + b, ch, r, col] = v

    @wp.kernel(module="unique", enable_backward=False)
    def accumulate(states: wp.array4d(dtype=dtype), hist: wp.array4d(dtype=dtype), x: wp.array4d(dtype=dtype),
                   aff: wp.array4d(dtype=dtype), conf: wp.array4d(dtype=dtype), sparse: wp.array4d(dtype=dtype),
                   sw: wp.array4d(dtype=dtype), wcp: wp.array4d(dtype=dtype), grad_x: wp.array4d(dtype=dtype),
                   grad_aff: wp.array4d(dtype=dtype), E: wp.array4d(dtype=dtype), grad_sparse: wp.array4d(dtype=dtype),
                   grad_sw: wp.array4d(dtype=dtype), T: int, d: int, has_sparse: int, inject_after: int,
                   derived: int, current: int, has_conf: int):
        # Per pixel i, over all steps: G_n = sum_t sum_ch h_t S_t(nb_n), G_c = sum_t sum_ch h_t Y_t;
        # grad_sparse, grad_sparse_weight (x'_t recomputed), the initial-centre and pre-blend
        # terms of grad_x; grad_affinity = E_n q_n with E_n = G_n - G_c (derived centre).
        # hist[t*B + b] = dL/dS_{t+1}.
        b, r, col = wp.tid()
        B = aff.shape[0]
        C = x.shape[1]
        H = aff.shape[2]
        W = aff.shape[3]
        one = dtype(1.0)
        w_s = dtype(0.0)
        if has_sparse != 0:
            w_s = sw[b, 0, r, col]
        wc = wcp[b, 0, r, col]
        # G_c
        gc = dtype(0.0)
        for t in range(T):
            blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
            for ch in range(C):
                h = hist[t * B + b, ch, r, col]
                if blend_t:
                    h = (one - w_s) * h
                y = x[b, ch, r, col]
                if current != 0:
                    y = states[t * B + b, ch, r, col]
                gc += h * y
        if derived == 0:
            grad_aff[b, kk // 2, r, col] = gc
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - k // 2) * d
            cc = col + (p % k - k // 2) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            rs = clampi(rr, H)
            cs = clampi(cc, W)
            g = dtype(0.0)
            if inside or zeros == 0:
                for t in range(T):
                    blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
                    for ch in range(C):
                        h = hist[t * B + b, ch, r, col]
                        if blend_t:
                            h = (one - w_s) * h
                        g += h * states[t * B + b, ch, rs, cs]
            e = g
            if derived != 0:
                e = g - gc
            qn = one
            if has_conf != 0:
                qn = dtype(0.0)
                if inside or zeros == 0:
                    qn = conf[b, 0, rs, cs]
                E[b, n, r, col] = e
            a_ch = n
            if derived == 0:
                a_ch = p
            grad_aff[b, a_ch, r, col] = e * qn
        # Sparse input, the initial centre and the pre-blend, per channel.
        pre_blend = has_sparse != 0 and inject_after == 0
        gw = dtype(0.0)
        for ch in range(C):
            gs = dtype(0.0)
            g0 = dtype(0.0)
            for t in range(T):
                blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
                g = hist[t * B + b, ch, r, col]
                h = g
                if blend_t:
                    h = (one - w_s) * g
                y = x[b, ch, r, col]
                if current != 0:
                    y = states[t * B + b, ch, r, col]
                if current == 0:
                    g0 += wc * h
                if blend_t:
                    xp = wc * y
                    for n in range(NB):
                        p = window_pos(n, kk)
                        rr = r + (p // k - k // 2) * d
                        cc = col + (p % k - k // 2) * d
                        inside = rr >= 0 and rr < H and cc >= 0 and cc < W
                        if inside or zeros == 0:
                            rs = clampi(rr, H)
                            cs = clampi(cc, W)
                            a_ch = n
                            if derived == 0:
                                a_ch = p
                            w = aff[b, a_ch, r, col]
                            if has_conf != 0:
                                w = w * conf[b, 0, rs, cs]
                            xp += w * states[t * B + b, ch, rs, cs]
                    gs += w_s * g
                    gw += (sparse[b, ch, r, col] - xp) * g
            gS0 = grad_x[b, ch, r, col]
            gx = gS0
            if pre_blend:
                gs += w_s * gS0
                gw += (sparse[b, ch, r, col] - x[b, ch, r, col]) * gS0
                gx = (one - w_s) * gS0
            grad_x[b, ch, r, col] = gx + g0
            if has_sparse != 0:
                grad_sparse[b, ch, r, col] = gs
        if has_sparse != 0:
            grad_sw[b, 0, r, col] = gw

    @wp.kernel(module="unique", enable_backward=False)
    def confidence_grad(aff: wp.array4d(dtype=dtype), E: wp.array4d(dtype=dtype), grad_conf: wp.array4d(dtype=dtype),
                        d: int, derived: int):
        b, r, col = wp.tid()
        H = aff.shape[2]
        W = aff.shape[3]
        total = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            dy = (p // k - k // 2) * d
            dx = (p % k - k // 2) * d
            a_ch = n
            if derived == 0:
                a_ch = p
            if zeros != 0:
                ri = r - dy
                ci = col - dx
                if ri >= 0 and ri < H and ci >= 0 and ci < W:
                    total += aff[b, a_ch, ri, ci] * E[b, n, ri, ci]
            else:
                for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                    for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                        total += aff[b, a_ch, ri, ci] * E[b, n, ri, ci]
        grad_conf[b, 0, r, col] = total

    return {
        "blend": blend,
        "forward_step": forward_step,
        "centre_weight": centre_weight,
        "backward_step": backward_step,
        "accumulate": accumulate,
        "confidence_grad": confidence_grad,
    }
