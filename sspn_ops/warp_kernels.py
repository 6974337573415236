"""NVIDIA Warp kernels of dilated propagation (the same maths as csrc/propagate.cpp).

One thread per pixel, all channels in the thread. Arrays are flat (1-D views of contiguous
NCHW tensors) indexed with 32-bit offsets: Warp's 4-D indexing computes a 64-bit byte offset
from four strides on every access, which the neighbour loops do two dozen times per pixel.
Kernels are built per (float type, kernel size, padding) on first use, never at import, and
Warp's kernel cache keeps the compiled modules across processes. Notation as in
csrc/propagate.cpp: S_t the state step t reads, w_n the weight of neighbour n (affinity times
the confidence at the neighbour), w_c the centre weight.

Flags are ints (0/1): Warp kernels take no Python bools. Absent optional inputs are passed as
1-element dummies with their flag 0. States and gradients of several steps live in one flat
buffer of batch-major slots: slot s of batch b starts at ((s*B + b)*C)*H*W.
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
    build (48 configurations) for no measurable gain on an H100.
    """
    kk = k * k
    NB = kk - 1
    half = k // 2
    centre = kk // 2

    @wp.kernel(module="unique", enable_backward=False)
    def blend(x: wp.array(dtype=dtype), sparse: wp.array(dtype=dtype), sw: wp.array(dtype=dtype),
              out: wp.array(dtype=dtype), C: int, H: int, W: int):
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        w = sw[b * P + rem]
        for ch in range(C):
            i = (b * C + ch) * P + rem
            out[i] = w * sparse[i] + (dtype(1.0) - w) * x[i]

    @wp.kernel(module="unique", enable_backward=False)
    def forward_step(S: wp.array(dtype=dtype), s_slot: int, x0: wp.array(dtype=dtype), aff: wp.array(dtype=dtype),
                     conf: wp.array(dtype=dtype), sparse: wp.array(dtype=dtype), sw: wp.array(dtype=dtype),
                     out: wp.array(dtype=dtype), o_slot: int, B: int, C: int, H: int, W: int, K: int, d: int,
                     do_blend: int, derived: int, current: int, has_conf: int):
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        r = rem // W
        col = rem - r * W
        s_base = (s_slot * B + b) * C * P
        o_base = (o_slot * B + b) * C * P
        a_base = b * K * P + rem
        q_base = b * P
        for ch in range(C):
            wsum = dtype(0.0)
            acc = dtype(0.0)
            sc = s_base + ch * P
            for n in range(NB):
                p = window_pos(n, kk)
                rr = r + (p // k - half) * d
                cc = col + (p % k - half) * d
                a_ch = n
                if derived == 0:
                    a_ch = p
                a = aff[a_base + a_ch * P]
                inside = rr >= 0 and rr < H and cc >= 0 and cc < W
                if inside or zeros == 0:
                    nb = clampi(rr, H) * W + clampi(cc, W)
                    w = a
                    if has_conf != 0:
                        w = a * conf[q_base + nb]
                    wsum += w
                    acc += w * S[sc + nb]
                elif has_conf == 0:
                    wsum += a  # outside with zero padding: no value, the weight stays
            wc = dtype(1.0) - wsum
            if derived == 0:
                wc = aff[a_base + centre * P]
            y = x0[(b * C + ch) * P + rem]
            if current != 0:
                y = S[sc + rem]
            v = wc * y + acc
            if do_blend != 0:
                w = sw[b * P + rem]
                v = w * sparse[(b * C + ch) * P + rem] + (dtype(1.0) - w) * v
            out[o_base + ch * P + rem] = v

    @wp.kernel(module="unique", enable_backward=False)
    def centre_weight(aff: wp.array(dtype=dtype), conf: wp.array(dtype=dtype), wc_out: wp.array(dtype=dtype),
                      H: int, W: int, K: int, d: int, derived: int, has_conf: int):
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        r = rem // W
        col = rem - r * W
        a_base = b * K * P + rem
        if derived == 0:
            wc_out[tid] = aff[a_base + centre * P]
            return
        wsum = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            a = aff[a_base + n * P]
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            if has_conf == 0:
                wsum += a
            elif inside or zeros == 0:
                wsum += a * conf[b * P + clampi(rr, H) * W + clampi(cc, W)]
        wc_out[tid] = dtype(1.0) - wsum

    @wp.kernel(module="unique", enable_backward=False)
    def backward_step(gin: wp.array(dtype=dtype), gin_slot: int, wcp: wp.array(dtype=dtype),
                      aff: wp.array(dtype=dtype), conf: wp.array(dtype=dtype), sw: wp.array(dtype=dtype),
                      gout: wp.array(dtype=dtype), gout_slot: int, B: int, C: int, H: int, W: int, K: int, d: int,
                      do_blend: int, derived: int, current: int, has_conf: int):
        # dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c(j) h(j),
        # h = (1-sw) dL/dS_{t+1} when step t blends.
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        r = rem // W
        col = rem - r * W
        g_base = (gin_slot * B + b) * C * P
        a_base = b * K * P
        for ch in range(C):
            gc = g_base + ch * P
            total = dtype(0.0)
            for n in range(NB):
                p = window_pos(n, kk)
                dy = (p // k - half) * d
                dx = (p % k - half) * d
                a_ch = n
                if derived == 0:
                    a_ch = p
                if zeros != 0:
                    # One source pixel per neighbour with zero padding.
                    ri = r - dy
                    ci = col - dx
                    if ri >= 0 and ri < H and ci >= 0 and ci < W:
                        src = ri * W + ci
                        h = gin[gc + src]
                        if do_blend != 0:
                            h = (dtype(1.0) - sw[b * P + src]) * h
                        total += aff[a_base + a_ch * P + src] * h
                else:
                    for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                        for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                            src = ri * W + ci
                            h = gin[gc + src]
                            if do_blend != 0:
                                h = (dtype(1.0) - sw[b * P + src]) * h
                            total += aff[a_base + a_ch * P + src] * h
            v = total
            if has_conf != 0:
                v = conf[b * P + rem] * total
            if current != 0:
                h = gin[gc + rem]
                if do_blend != 0:
                    h = (dtype(1.0) - sw[b * P + rem]) * h
                v += wcp[b * P + rem] * h
            gout[(gout_slot * B + b) * C * P + ch * P + rem] = v

    @wp.kernel(module="unique", enable_backward=False)
    def accumulate(states: wp.array(dtype=dtype), hist: wp.array(dtype=dtype), x: wp.array(dtype=dtype),
                   aff: wp.array(dtype=dtype), conf: wp.array(dtype=dtype), sparse: wp.array(dtype=dtype),
                   sw: wp.array(dtype=dtype), wcp: wp.array(dtype=dtype), grad_x: wp.array(dtype=dtype),
                   grad_aff: wp.array(dtype=dtype), E: wp.array(dtype=dtype), grad_sparse: wp.array(dtype=dtype),
                   grad_sw: wp.array(dtype=dtype), T: int, B: int, C: int, H: int, W: int, K: int, d: int,
                   has_sparse: int, inject_after: int, derived: int, current: int, has_conf: int):
        # Per pixel i, over all steps: G_n = sum_t sum_ch h_t S_t(nb_n), G_c = sum_t sum_ch h_t Y_t;
        # grad_sparse, grad_sparse_weight (x'_t recomputed), the initial-centre and pre-blend
        # terms of grad_x; grad_affinity = E_n q_n with E_n = G_n - G_c (derived centre).
        # hist slot t holds dL/dS_{t+1}; states slot t holds S_t.
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        r = rem // W
        col = rem - r * W
        one = dtype(1.0)
        a_base = b * K * P + rem
        w_s = dtype(0.0)
        if has_sparse != 0:
            w_s = sw[b * P + rem]
        wc = wcp[b * P + rem]
        gc = dtype(0.0)
        for t in range(T):
            blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
            for ch in range(C):
                o = ((t * B + b) * C + ch) * P + rem
                h = hist[o]
                if blend_t:
                    h = (one - w_s) * h
                y = x[(b * C + ch) * P + rem]
                if current != 0:
                    y = states[o]
                gc += h * y
        if derived == 0:
            grad_aff[a_base + centre * P] = gc
        for n in range(NB):
            p = window_pos(n, kk)
            rr = r + (p // k - half) * d
            cc = col + (p % k - half) * d
            inside = rr >= 0 and rr < H and cc >= 0 and cc < W
            nb = clampi(rr, H) * W + clampi(cc, W)
            g = dtype(0.0)
            if inside or zeros == 0:
                for t in range(T):
                    blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
                    for ch in range(C):
                        base = ((t * B + b) * C + ch) * P
                        h = hist[base + rem]
                        if blend_t:
                            h = (one - w_s) * h
                        g += h * states[base + nb]
            e = g
            if derived != 0:
                e = g - gc
            qn = one
            if has_conf != 0:
                qn = dtype(0.0)
                if inside or zeros == 0:
                    qn = conf[b * P + nb]
                E[(b * NB + n) * P + rem] = e
            a_ch = n
            if derived == 0:
                a_ch = p
            grad_aff[a_base + a_ch * P] = e * qn
        # Sparse input, the initial centre and the pre-blend, per channel.
        pre_blend = has_sparse != 0 and inject_after == 0
        gw = dtype(0.0)
        for ch in range(C):
            gs = dtype(0.0)
            g0 = dtype(0.0)
            xi = (b * C + ch) * P + rem
            for t in range(T):
                blend_t = has_sparse != 0 and (inject_after != 0 or t + 1 < T)
                base = ((t * B + b) * C + ch) * P
                g = hist[base + rem]
                h = g
                if blend_t:
                    h = (one - w_s) * g
                if current == 0:
                    g0 += wc * h
                if blend_t:
                    y = x[xi]
                    if current != 0:
                        y = states[base + rem]
                    xp = wc * y
                    for n in range(NB):
                        p = window_pos(n, kk)
                        rr = r + (p // k - half) * d
                        cc = col + (p % k - half) * d
                        inside = rr >= 0 and rr < H and cc >= 0 and cc < W
                        if inside or zeros == 0:
                            nb = clampi(rr, H) * W + clampi(cc, W)
                            a_ch = n
                            if derived == 0:
                                a_ch = p
                            w = aff[a_base + a_ch * P]
                            if has_conf != 0:
                                w = w * conf[b * P + nb]
                            xp += w * states[base + nb]
                    gs += w_s * g
                    gw += (sparse[xi] - xp) * g
            gS0 = grad_x[xi]
            gx = gS0
            if pre_blend:
                gs += w_s * gS0
                gw += (sparse[xi] - x[xi]) * gS0
                gx = (one - w_s) * gS0
            grad_x[xi] = gx + g0
            if has_sparse != 0:
                grad_sparse[xi] = gs
        if has_sparse != 0:
            grad_sw[b * P + rem] = gw

    @wp.kernel(module="unique", enable_backward=False)
    def confidence_grad(aff: wp.array(dtype=dtype), E: wp.array(dtype=dtype), grad_conf: wp.array(dtype=dtype),
                        H: int, W: int, K: int, d: int, derived: int):
        tid = wp.tid()
        P = H * W
        b = tid // P
        rem = tid - b * P
        r = rem // W
        col = rem - r * W
        total = dtype(0.0)
        for n in range(NB):
            p = window_pos(n, kk)
            dy = (p // k - half) * d
            dx = (p % k - half) * d
            a_ch = n
            if derived == 0:
                a_ch = p
            if zeros != 0:
                ri = r - dy
                ci = col - dx
                if ri >= 0 and ri < H and ci >= 0 and ci < W:
                    src = ri * W + ci
                    total += aff[(b * K + a_ch) * P + src] * E[(b * NB + n) * P + src]
            else:
                for ri in range(sources_lo(r, dy, H, zeros), sources_hi(r, dy, H, zeros) + 1):
                    for ci in range(sources_lo(col, dx, W, zeros), sources_hi(col, dx, W, zeros) + 1):
                        src = ri * W + ci
                        total += aff[(b * K + a_ch) * P + src] * E[(b * NB + n) * P + src]
        grad_conf[tid] = total

    return {
        "blend": blend,
        "forward_step": forward_step,
        "centre_weight": centre_weight,
        "backward_step": backward_step,
        "accumulate": accumulate,
        "confidence_grad": confidence_grad,
    }
