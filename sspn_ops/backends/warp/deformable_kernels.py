"""NVIDIA Warp kernels of deformable propagation (the maths of csrc/deformable/deformable.cpp).

The forward is a gather (one thread per pixel). The gradient with respect to the propagated
state is a scatter to the bilinear corners of every sample. By default `param_grad` does it
with float atomics, in the same pass as the affinity and offset gradients (as DCN's backward
does). For torch.use_deterministic_algorithms the backward instead builds the transpose of the
sampling pattern as a CSR list (per target pixel, the samples that read it, in a fixed order):
the offsets do not change from step to step, so the list is built once per call and every step
is then a gather (`gather_grad`).

Entry codes: e = ((b*P + pixel) * kk + pos) * 4 + corner, corners 00, 01, 10, 11 (row, column);
after sorting, `entry_weights` replaces each code by its source pixel and stores its weight.
Arrays are flat 1-D views of contiguous tensors, indexed with 32-bit offsets; states live in one
(2, T, B, C, H, W) buffer ([0][t] = S_t, the input of step t; [1][t] = y_t, its output).
"""

# No "from __future__ import annotations": Warp reads the annotations as objects, and those of
# the kernels defined in kernels() refer to its local dtype.
import functools

import warp as wp

from .dilated_kernels import pixel_of

BLOCK = 256
OPTIONS = dict(module="unique", enable_backward=False, grid_stride=False, module_options={"max_unroll": 64})
# At most 128 registers: at 64 (256x4) the forward step spilled 120 bytes, and on an H100 it ran
# 14-16% slower than at 256x2 (benchmarks/NOTES.md, the deformable runs); the backward the same.
KERNEL = wp.kernel(launch_bounds=(BLOCK, 2), **OPTIONS)


@functools.lru_cache(maxsize=None)
def kernels(dtype, k: int) -> dict:
    """The kernels for one float type and kernel size, built on first use."""
    kk = k * k
    half = k // 2

    @wp.func
    def sample_cell(off: wp.array(dtype=dtype), b: int, pix: int, r: int, col: int, pos: int, H: int, W: int, d: int):
        """The bilinear cell of window position `pos` of pixel (r, col), sampled at
        p + p_pos + offset: its top-left corner (y0, x0), the fractions (ly, lx), and 1 where
        the position is NaN or +-Inf (docs/design.md, "The op": the sample is NaN), 0 elsewhere.

        The position is clamped to [-2, H+1] x [-2, W+1] before its floor becomes an int:
        Warp's float clamp takes the non-NaN operand (fmin/fmax), so a NaN lands at -2 and an
        Inf at a border just outside, with all four corners outside and finite fractions; no
        int is made from a NaN or an out-of-range float (undefined behaviour), and such a
        sample is never scattered or listed. r + (pos//k - half)*d fits in int32:
        contract.max_dilation."""
        P = H * W
        o = (b * 2 * kk + 2 * pos) * P + pix
        py = dtype(r + (pos // k - half) * d) + off[o]
        px = dtype(col + (pos % k - half) * d) + off[o + P]
        bad = wp.where(wp.isfinite(py) and wp.isfinite(px), 0, 1)
        py = wp.clamp(py, dtype(-2.0), dtype(H + 1))
        px = wp.clamp(px, dtype(-2.0), dtype(W + 1))
        fy = wp.floor(py)
        fx = wp.floor(px)
        return int(fy), int(fx), py - fy, px - fx, bad

    @wp.func
    def sample_cell_nan(
        off: wp.array(dtype=dtype), b: int, pix: int, r: int, col: int, pos: int, H: int, W: int, d: int
    ):
        """sample_cell for the forward's gather: a NaN sample's cell is moved to (0, 0), always
        inside the image, with NaN fractions, so that its corner weights and hence its value are
        NaN with nothing kept aside for the corner loop (a separate NaN select after it cost the
        step a quarter of its time on an H100)."""
        y0, x0, ly, lx, bad = sample_cell(off, b, pix, r, col, pos, H, W, d)
        nan = dtype(wp.nan)
        return wp.where(bad != 0, 0, y0), wp.where(bad != 0, 0, x0), wp.where(bad != 0, nan, ly), lx

    @wp.func
    def corner_weights(c: int, ly: dtype, lx: dtype):
        """Row and column weights (wy, wx) of corner c of a cell: 00, 01, 10, 11."""
        one = dtype(1.0)
        return wp.where(c // 2 == 0, one - ly, ly), wp.where(c % 2 == 0, one - lx, lx)

    @wp.func
    def corner_ok(yy: int, xx: int, H: int, W: int) -> int:
        if yy >= 0 and yy < H and xx >= 0 and xx < W:
            return 1
        return 0

    @KERNEL
    def step(
        S: wp.array(dtype=dtype),
        s_base: int,
        aff: wp.array(dtype=dtype),
        off: wp.array(dtype=dtype),
        y: wp.array(dtype=dtype),
        y_base: int,
        write_y: int,
        nxt: wp.array(dtype=dtype),
        nxt_base: int,
        blend: int,
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        B: int,
        C: int,
        H: int,
        W: int,
        d: int,
    ):
        # y(p) = sum_pos a_pos(p) * bilinear(S, p + p_pos + offset_pos(p)), corners outside 0;
        # y is stored if write_y, and nxt = sw*sparse + (1-sw)*y (blend) or y (the next
        # step's input, or the output) always: no separate blend or copy per step.
        tid = wp.tid()
        P = H * W
        b, pix, r, col = pixel_of(tid, H, W)
        zero = dtype(0.0)
        s = zero
        if blend != 0:
            s = sw[b * P + pix]
        for ch in range(C):
            plane = s_base + (b * C + ch) * P
            acc = zero
            for pos in range(kk):
                y0, x0, ly, lx = sample_cell_nan(off, b, pix, r, col, pos, H, W, d)
                v = zero
                for c in range(4):
                    yy = y0 + c // 2
                    xx = x0 + c % 2
                    wy, wx = corner_weights(c, ly, lx)
                    ok = corner_ok(yy, xx, H, W)
                    val = S[plane + wp.clamp(yy, 0, H - 1) * W + wp.clamp(xx, 0, W - 1)]
                    v += wp.where(ok != 0, wy * wx * val, zero)
                acc += aff[(b * kk + pos) * P + pix] * v
            i = (b * C + ch) * P + pix
            if write_y != 0:
                y[y_base + i] = acc
            if blend != 0:
                acc = s * sparse[i] + (dtype(1.0) - s) * acc
            nxt[nxt_base + i] = acc

    @KERNEL
    def param_grad(
        S: wp.array(dtype=dtype),
        s_base: int,
        h: wp.array(dtype=dtype),
        aff: wp.array(dtype=dtype),
        off: wp.array(dtype=dtype),
        ga: wp.array(dtype=dtype),
        go: wp.array(dtype=dtype),
        acc: wp.array(dtype=dtype),
        scatter: int,
        B: int,
        C: int,
        H: int,
        W: int,
        d: int,
    ):
        # Own-pixel gradients of one step, added to ga (B,kk,H,W) and go (B,2kk,H,W): each
        # element has one owner thread, so the sums are deterministic. With scatter, also the
        # state gradient: h * a_pos * corner weight added to acc (B,C,H,W) at every corner
        # inside, by float atomics (fast, summation order not fixed: the gather_grad path
        # serves torch.use_deterministic_algorithms).
        tid = wp.tid()
        P = H * W
        b, pix, r, col = pixel_of(tid, H, W)
        zero = dtype(0.0)
        one = dtype(1.0)
        for pos in range(kk):
            # A NaN sample (bad) reads no corner: it scatters nothing and its offset gradient
            # is 0, but its value is NaN whatever the affinity, so is dL/da.
            y0, x0, ly, lx, bad = sample_cell(off, b, pix, r, col, pos, H, W, d)
            a = aff[(b * kk + pos) * P + pix]
            g_a = zero
            g_y = zero
            g_x = zero
            for ch in range(C):
                plane = s_base + (b * C + ch) * P
                hv = h[(b * C + ch) * P + pix]
                v = zero
                vy = zero
                vx = zero
                for c in range(4):
                    yy = y0 + c // 2
                    xx = x0 + c % 2
                    wy, wx = corner_weights(c, ly, lx)
                    dwy = wp.where(c // 2 == 0, -one, one)  # d(wy)/dy
                    dwx = wp.where(c % 2 == 0, -one, one)
                    ok = corner_ok(yy, xx, H, W)
                    val = wp.where(ok != 0, S[plane + wp.clamp(yy, 0, H - 1) * W + wp.clamp(xx, 0, W - 1)], zero)
                    if scatter != 0 and ok != 0:
                        wp.atomic_add(acc, plane - s_base + yy * W + xx, hv * a * wy * wx)
                    v += wy * wx * val
                    vy += dwy * wx * val
                    vx += wy * dwx * val
                g_a += hv * v
                g_y += hv * a * vy
                g_x += hv * a * vx
            ga[(b * kk + pos) * P + pix] += wp.where(bad != 0, dtype(wp.nan), g_a)
            go[(b * 2 * kk + 2 * pos) * P + pix] += g_y
            go[(b * 2 * kk + 2 * pos + 1) * P + pix] += g_x

    @KERNEL
    def list_targets(
        off: wp.array(dtype=dtype),
        counts: wp.array(dtype=wp.int32),
        rowptr: wp.array(dtype=wp.int32),
        cursor: wp.array(dtype=wp.int32),
        ent: wp.array(dtype=wp.int32),
        B: int,
        H: int,
        W: int,
        d: int,
        fill: int,
    ):
        # Pass 1 (fill=0): counts[b*P + j] = how many (pixel, pos, corner) samples read pixel j.
        # Pass 2 (fill=1): each sample's code into a slot of row j; integer atomics only hand out
        # the slots, and sort_rows then fixes the order within each row.
        tid = wp.tid()
        P = H * W
        b, pix, r, col = pixel_of(tid, H, W)
        for pos in range(kk):
            y0, x0, _ly, _lx, _bad = sample_cell(off, b, pix, r, col, pos, H, W, d)  # bad: no corner inside
            for c in range(4):
                yy = y0 + c // 2
                xx = x0 + c % 2
                if corner_ok(yy, xx, H, W) != 0:
                    row = b * P + yy * W + xx
                    if fill == 0:
                        wp.atomic_add(counts, row, 1)
                    else:
                        ent[rowptr[row] + wp.atomic_add(cursor, row, 1)] = ((b * P + pix) * kk + pos) * 4 + c

    @KERNEL
    def sort_rows(rowptr: wp.array(dtype=wp.int32), ent: wp.array(dtype=wp.int32)):
        # Heapsort of one row's entry codes (in place, O(n log n) even for a row that many
        # samples read): the summation order of gather_grad is then fixed.
        row = wp.tid()
        lo = rowptr[row]
        n = rowptr[row + 1] - lo
        start = n // 2 - 1
        end = n
        while end > 1:
            if start >= 0:
                root = start
                start -= 1
            else:
                end -= 1
                tmp = ent[lo + end]
                ent[lo + end] = ent[lo]
                ent[lo] = tmp
                root = 0
            # sift down
            while 2 * root + 1 < end:
                child = 2 * root + 1
                if child + 1 < end and ent[lo + child] < ent[lo + child + 1]:
                    child += 1
                if ent[lo + root] < ent[lo + child]:
                    tmp = ent[lo + root]
                    ent[lo + root] = ent[lo + child]
                    ent[lo + child] = tmp
                    root = child
                else:
                    root = end  # done

    @KERNEL
    def entry_weights(
        rowptr: wp.array(dtype=wp.int32),
        ent: wp.array(dtype=wp.int32),
        aff: wp.array(dtype=dtype),
        off: wp.array(dtype=dtype),
        w: wp.array(dtype=dtype),
        H: int,
        W: int,
        d: int,
    ):
        # Once per backward (the offsets and affinities are the same at every step): each
        # sorted entry's code becomes its source pixel (within the image) and w its weight
        # a_pos(source) * corner weight, so that a step reads two sequential arrays and one
        # gathered plane instead of recomputing four dependent loads per entry.
        tid = wp.tid()
        P = H * W
        b = tid // P
        for slot in range(rowptr[tid], rowptr[tid + 1]):
            e = ent[slot]
            c = e % 4
            sp = e // 4  # (b*P + pixel) * kk + pos
            pos = sp % kk
            src = sp // kk - b * P
            r = src // W
            col = src - r * W
            _y0, _x0, ly, lx, _bad = sample_cell(off, b, src, r, col, pos, H, W, d)  # listed: finite
            wy, wx = corner_weights(c, ly, lx)
            w[slot] = aff[(b * kk + pos) * P + src] * wy * wx
            ent[slot] = src

    @KERNEL
    def gather_grad(
        h: wp.array(dtype=dtype),
        rowptr: wp.array(dtype=wp.int32),
        src: wp.array(dtype=wp.int32),
        w: wp.array(dtype=dtype),
        g_out: wp.array(dtype=dtype),
        before: int,
        xt: wp.array(dtype=dtype),
        xt_base: int,
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        grad_sparse: wp.array(dtype=dtype),
        grad_sw: wp.array(dtype=dtype),
        B: int,
        C: int,
        H: int,
        W: int,
    ):
        # dL/dS(j) = sum over the samples e that read j of w(e) * h(source(e)), in the sorted
        # order of the entries (deterministic). With before (the step's input was
        # S = sw*sparse + (1-sw)*x_t) the blend's gradient in the same pass, each thread owning
        # its pixel: g_out = (1-sw) dL/dS, grad_sparse += sw dL/dS,
        # grad_sw += sum_c (sparse - x_t) dL/dS; otherwise g_out = dL/dS.
        tid = wp.tid()
        P = H * W
        b = tid // P
        j = tid - b * P
        lo = rowptr[tid]
        hi = rowptr[tid + 1]
        s = dtype(0.0)
        if before != 0:
            s = sw[tid]
        acc = dtype(0.0)
        for ch in range(C):
            plane = (b * C + ch) * P
            total = dtype(0.0)
            for slot in range(lo, hi):
                total += w[slot] * h[plane + src[slot]]
            i = plane + j
            if before != 0:
                grad_sparse[i] = grad_sparse[i] + s * total
                acc += (sparse[i] - xt[xt_base + i]) * total
                total = (dtype(1.0) - s) * total
            g_out[i] = total
        if before != 0:
            grad_sw[tid] = grad_sw[tid] + acc

    @KERNEL
    def blend_grad(
        g: wp.array(dtype=dtype),
        y: wp.array(dtype=dtype),
        y_base: int,
        sparse: wp.array(dtype=dtype),
        sw: wp.array(dtype=dtype),
        g_out: wp.array(dtype=dtype),
        grad_sparse: wp.array(dtype=dtype),
        grad_sw: wp.array(dtype=dtype),
        clear: int,
        C: int,
        H: int,
        W: int,
    ):
        # Through a blend out = sw*sparse + (1-sw)*y, one pass per pixel: g_out = (1-sw) g,
        # grad_sparse += sw g, grad_sw += sum_c (sparse - y) g. With clear, g is zeroed once
        # read, ready as the next step's scatter target.
        tid = wp.tid()
        P = H * W
        b = tid // P
        j = tid - b * P
        s = sw[tid]
        acc = dtype(0.0)
        for ch in range(C):
            i = (b * C + ch) * P + j
            gv = g[i]
            if clear != 0:
                g[i] = dtype(0.0)
            grad_sparse[i] = grad_sparse[i] + s * gv
            acc += (sparse[i] - y[y_base + i]) * gv
            g_out[i] = (dtype(1.0) - s) * gv
        grad_sw[tid] = grad_sw[tid] + acc

    return {
        "step": step,
        "param_grad": param_grad,
        "list_targets": list_targets,
        "sort_rows": sort_rows,
        "entry_weights": entry_weights,
        "gather_grad": gather_grad,
        "blend_grad": blend_grad,
    }
