//! The inference kernels and which one this process takes.
//!
//! Three paths: the portable code (what the compiler makes of plain loops for the build's
//! target, baseline x86-64 by default), AVX2 with FMA (8 lanes) and AVX-512F (16 lanes).
//! The best the CPU has is taken, once per process; `IMITATE_KERNEL=portable|avx2|avx512`
//! forces one (a CPU that lacks it is an error: [`check_env`]), so the slower paths can be
//! measured on a faster machine. The kernels sum in different orders, so their actions
//! differ in the last bits: every path is tested against the portable one to a tolerance,
//! and hosts whose kernels differ are refused at join ([`crate::inference_kernel`] names
//! the kernel).

use std::sync::OnceLock;

/// One inference path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Portable,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F.
    Avx512,
}

/// The environment variable that forces a kernel.
pub const KERNEL_ENV: &str = "IMITATE_KERNEL";

impl Kernel {
    pub const ALL: [Kernel; 3] = [Kernel::Portable, Kernel::Avx2, Kernel::Avx512];

    /// Its name, as `IMITATE_KERNEL` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The fastest kernel this CPU runs.
    pub fn best() -> Kernel {
        *Kernel::ALL
            .iter()
            .rev()
            .find(|k| k.available())
            .unwrap_or(&Kernel::Portable)
    }

    /// This process's kernel ([`kernel`]) first, then every other this CPU runs, fastest
    /// first: what a benchmark measures to compare the paths in one process.
    pub fn this_then_others() -> impl Iterator<Item = Kernel> {
        let ours = kernel();
        std::iter::once(ours).chain(
            Kernel::ALL
                .into_iter()
                .rev()
                .filter(move |k| *k != ours && k.available()),
        )
    }

    /// The kernel `IMITATE_KERNEL`'s value asks for (`auto` or empty: the best).
    pub fn from_name(value: &str) -> Result<Kernel, String> {
        let value = value.trim();
        if value.is_empty() || value == "auto" {
            return Ok(Kernel::best());
        }
        let Some(k) = Kernel::ALL.into_iter().find(|k| k.name() == value) else {
            return Err(format!(
                "{KERNEL_ENV}={value}: not a kernel (auto, portable, avx2 or avx512)"
            ));
        };
        if !k.available() {
            return Err(format!(
                "{KERNEL_ENV}={value}: this CPU cannot run it (it has: {})",
                Kernel::ALL
                    .iter()
                    .filter(|k| k.available())
                    .map(|k| k.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(k)
    }
}

/// The kernel `IMITATE_KERNEL` asks for, or the error to stop on: commands check it
/// before anything starts, so a wrong value never silently runs another path.
pub fn check_env() -> Result<Kernel, String> {
    match std::env::var(KERNEL_ENV) {
        Ok(v) => Kernel::from_name(&v),
        Err(std::env::VarError::NotPresent) => Ok(Kernel::best()),
        Err(std::env::VarError::NotUnicode(_)) => Err(format!("{KERNEL_ENV} is not UTF-8")),
    }
}

/// This process's kernel, chosen on first use ([`check_env`]; a value it refuses, which
/// the commands have already stopped on, falls back to the best kernel).
pub fn kernel() -> Kernel {
    static CHOSEN: OnceLock<Kernel> = OnceLock::new();
    *CHOSEN.get_or_init(|| check_env().unwrap_or_else(|_| Kernel::best()))
}

/// `a . b` on kernel `k`.
#[inline]
pub(crate) fn dot(k: Kernel, a: &[f32], b: &[f32]) -> f32 {
    match k {
        // SAFETY (both): a kernel is only ever one its CPU can run (`Kernel::available`
        // is checked wherever one is chosen).
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { dot_avx512(a, b) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { dot_avx2(a, b) },
        _ => dot_portable(a, b),
    }
}

/// Whether kernel `k` has a product over packed weights ([`pack`]) worth taking for a
/// layer of `outputs` outputs (a narrow layer is a few dot products, which the other path
/// does better).
pub(crate) fn has_packed(k: Kernel, outputs: usize) -> bool {
    match k {
        Kernel::Avx512 => outputs >= 16,
        Kernel::Avx2 => outputs >= 8,
        Kernel::Portable => false,
    }
}

/// The width of the AVX2 kernel's panels: 8 vectors of 8 outputs.
const PANEL: usize = 64;

/// Lays weights `w` (`[outputs, inputs]`, row-major) out for kernel `k`'s product into
/// `packed`: for AVX-512 transposed (`[inputs, outputs]`); for AVX2 in panels of 64
/// outputs (the last one narrower), each `[inputs, width]`, so the product reads each
/// panel as one contiguous stream.
pub(crate) fn pack(k: Kernel, w: &[f32], inputs: usize, outputs: usize, packed: &mut Vec<f32>) {
    assert_eq!(w.len(), inputs * outputs);
    packed.clear();
    packed.resize(w.len(), 0.0);
    let panel = match k {
        Kernel::Avx2 => PANEL,
        _ => outputs.max(1),
    };
    let mut block = 0;
    while block < outputs {
        let width = panel.min(outputs - block);
        let base = block * inputs;
        for i in 0..inputs {
            for o in 0..width {
                packed[base + i * width + o] = w[(block + o) * inputs + i];
            }
        }
        block += width;
    }
}

/// `out = bias + x W` for `n` rows of `x` (`[n, inputs]`) into `out` (`[n, outputs]`),
/// the weights [`pack`]ed for kernel `k` (one that [`has_packed`]). Each output is the
/// bias plus its inputs' products fused in input order, whatever `n`: a row's outputs are
/// bit-identical alone or in a batch (the AVX2 kernel takes rows 4 at a time, so each
/// weight read serves 4 rows).
pub(crate) fn product_packed(
    k: Kernel,
    packed: &[f32],
    bias: &[f32],
    x: &[f32],
    n: usize,
    out: &mut [f32],
) {
    let outputs = bias.len();
    let inputs = packed.len() / outputs.max(1);
    assert!(packed.len() == inputs * outputs && x.len() >= n * inputs && out.len() >= n * outputs);
    // The AVX2 kernel takes whole groups of 4 rows first.
    let grouped = if k == Kernel::Avx2 { n / 4 * 4 } else { 0 };
    // SAFETY (all): a kernel is only ever one its CPU can run; the sizes are checked
    // above and each call gets its rows' slices.
    for r in (0..grouped).step_by(4) {
        let (xr, or) = (
            &x[r * inputs..(r + 4) * inputs],
            &mut out[r * outputs..(r + 4) * outputs],
        );
        #[cfg(target_arch = "x86_64")]
        unsafe {
            matvec4_avx2(packed, bias, xr, or)
        };
    }
    for r in grouped..n {
        let (xr, or) = (
            &x[r * inputs..(r + 1) * inputs],
            &mut out[r * outputs..(r + 1) * outputs],
        );
        match k {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { matvec_t_avx512(packed, bias, xr, or) },
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { matvec_avx2(packed, bias, xr, or) },
            _ => unreachable!("the portable path has no packed product"),
        }
    }
}

/// A dot product written so the compiler vectorises it (8 independent accumulators).
#[inline]
pub(crate) fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// The dot product on 16-lane fused multiply-adds, two accumulators, the tail masked.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let (mut s0, mut s1) = (_mm512_setzero_ps(), _mm512_setzero_ps());
    let mut i = 0;
    // SAFETY (all loads): every offset read is below `n`, the length of both slices; the
    // tail's mask covers only the `n - i` lanes left.
    while i + 32 <= n {
        unsafe {
            s0 = _mm512_fmadd_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)), s0);
            s1 = _mm512_fmadd_ps(
                _mm512_loadu_ps(pa.add(i + 16)),
                _mm512_loadu_ps(pb.add(i + 16)),
                s1,
            );
        }
        i += 32;
    }
    while i < n {
        let left = (n - i).min(16);
        let mask: __mmask16 = if left == 16 {
            0xFFFF
        } else {
            (1u16 << left) - 1
        };
        unsafe {
            s0 = _mm512_fmadd_ps(
                _mm512_maskz_loadu_ps(mask, pa.add(i)),
                _mm512_maskz_loadu_ps(mask, pb.add(i)),
                s0,
            );
        }
        i += left;
    }
    _mm512_reduce_add_ps(_mm512_add_ps(s0, s1))
}

/// The mask of AVX's masked loads and stores for lanes `0..left` of 8 (`left <= 8`): each
/// lane's sign bit set where it is to be read or written.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn lanes_avx2(left: usize) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(left as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// The sum of the 8 lanes of `v`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn hsum_avx2(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let q = _mm_add_ps(q, _mm_movehl_ps(q, q));
    _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps(q, q, 1)))
}

/// The dot product on 8-lane fused multiply-adds, two accumulators, the tail masked.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut i = 0;
    // SAFETY (all loads): every offset read is below `n`, the length of both slices; the
    // tail's mask covers only the `n - i` lanes left (a masked-out lane is not read).
    while i + 16 <= n {
        unsafe {
            s0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), s0);
            s1 = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i + 8)),
                _mm256_loadu_ps(pb.add(i + 8)),
                s1,
            );
        }
        i += 16;
    }
    while i < n {
        let left = (n - i).min(8);
        let mask = lanes_avx2(left);
        unsafe {
            s0 = _mm256_fmadd_ps(
                _mm256_maskload_ps(pa.add(i), mask),
                _mm256_maskload_ps(pb.add(i), mask),
                s0,
            );
        }
        i += left;
    }
    hsum_avx2(_mm256_add_ps(s0, s1))
}

/// One row of [`product_packed`] on AVX-512F (weights transposed): outputs in blocks of 256 (16 accumulators of 16 lanes, the
/// tail masked), one broadcast input at a time.
///
/// # Safety
/// The CPU must have AVX-512F; `wt.len() == x.len() * out.len()`, `bias.len() == out.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn matvec_t_avx512(wt: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    const ACC: usize = 16;
    let outputs = out.len();
    let lanes = |start: usize| -> __mmask16 {
        let left = outputs.saturating_sub(start).min(16);
        if left == 16 {
            0xFFFF
        } else {
            ((1u32 << left) - 1) as __mmask16
        }
    };
    let mut block = 0;
    while block < outputs {
        let mut masks = [0 as __mmask16; ACC];
        let mut acc = [_mm512_setzero_ps(); ACC];
        // SAFETY (all loads and stores): a lane is read or written only where its mask is
        // set, i.e. at an output index below `outputs`, and input rows are below `inputs`.
        for j in 0..ACC {
            masks[j] = lanes(block + 16 * j);
            if masks[j] != 0 {
                acc[j] =
                    unsafe { _mm512_maskz_loadu_ps(masks[j], bias.as_ptr().add(block + 16 * j)) };
            }
        }
        for (i, &xi) in x.iter().enumerate() {
            let xv = _mm512_set1_ps(xi);
            let row = unsafe { wt.as_ptr().add(i * outputs + block) };
            for j in 0..ACC {
                if masks[j] != 0 {
                    let w = unsafe { _mm512_maskz_loadu_ps(masks[j], row.add(16 * j)) };
                    acc[j] = _mm512_fmadd_ps(w, xv, acc[j]);
                }
            }
        }
        for j in 0..ACC {
            if masks[j] != 0 {
                unsafe {
                    _mm512_mask_storeu_ps(out.as_mut_ptr().add(block + 16 * j), masks[j], acc[j])
                };
            }
        }
        block += 16 * ACC;
    }
}

/// One row of [`product_packed`] on AVX2 and FMA: each panel's up to 64 outputs in 8
/// accumulators of 8 lanes (with the broadcast input and a load, within the 16 registers),
/// one broadcast input at a time; whole vectors are read plainly, a panel's last partial
/// one masked.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `wt` packed for AVX2, `x.len()` inputs by
/// `out.len()` outputs; `bias.len() == out.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn matvec_avx2(wt: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    const ACC: usize = PANEL / 8;
    let (inputs, outputs) = (x.len(), out.len());
    let mut block = 0;
    while block < outputs {
        let width = (outputs - block).min(PANEL);
        let (whole, left) = (width / 8, width % 8);
        let tail = lanes_avx2(left);
        let mut acc = [_mm256_setzero_ps(); ACC];
        // SAFETY (all loads and stores): the panel at `block * inputs` holds `inputs` rows
        // of `width`; vector j covers outputs block + 8j .. + 8, below `outputs` for
        // j < whole; vector `whole` is read and written through `tail`, its lanes below
        // `outputs` only.
        let (b, o, panel) = unsafe {
            (
                bias.as_ptr().add(block),
                out.as_mut_ptr().add(block),
                wt.as_ptr().add(block * inputs),
            )
        };
        for (j, a) in acc.iter_mut().enumerate().take(whole) {
            *a = unsafe { _mm256_loadu_ps(b.add(8 * j)) };
        }
        if left > 0 {
            acc[whole] = unsafe { _mm256_maskload_ps(b.add(8 * whole), tail) };
        }
        if whole == ACC {
            for (i, &xi) in x.iter().enumerate() {
                let xv = _mm256_set1_ps(xi);
                let row = unsafe { panel.add(i * PANEL) };
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(unsafe { _mm256_loadu_ps(row.add(8 * j)) }, xv, *a);
                }
            }
        } else {
            for (i, &xi) in x.iter().enumerate() {
                let xv = _mm256_set1_ps(xi);
                let row = unsafe { panel.add(i * width) };
                for (j, a) in acc.iter_mut().enumerate().take(whole) {
                    *a = _mm256_fmadd_ps(unsafe { _mm256_loadu_ps(row.add(8 * j)) }, xv, *a);
                }
                if left > 0 {
                    let w = unsafe { _mm256_maskload_ps(row.add(8 * whole), tail) };
                    acc[whole] = _mm256_fmadd_ps(w, xv, acc[whole]);
                }
            }
        }
        for (j, a) in acc.iter().enumerate().take(whole) {
            unsafe { _mm256_storeu_ps(o.add(8 * j), *a) };
        }
        if left > 0 {
            unsafe { _mm256_maskstore_ps(o.add(8 * whole), tail, acc[whole]) };
        }
        block += PANEL;
    }
}

/// Four rows of [`product_packed`] on AVX2 and FMA: within each panel, strips of 16
/// outputs (two vectors, the last partial ones masked) for the 4 rows at once, 8
/// accumulators, so each weight vector loaded serves 4 rows; per output the same fused
/// sum in input order as [`matvec_avx2`].
///
/// # Safety
/// The CPU must have AVX2 and FMA; `wt` packed for AVX2 with `bias.len()` outputs;
/// `x` holds 4 rows of `wt.len() / bias.len()` inputs, `out` 4 rows of outputs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn matvec4_avx2(wt: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let outputs = bias.len();
    let inputs = x.len() / 4;
    let (px, po) = (x.as_ptr(), out.as_mut_ptr());
    let mut block = 0;
    while block < outputs {
        let width = (outputs - block).min(PANEL);
        // SAFETY (the panel): it starts at `block * inputs` and holds `inputs` rows of
        // `width` (see `pack`).
        let panel = unsafe { wt.as_ptr().add(block * inputs) };
        let mut strip = 0;
        while strip < width {
            let sw = (width - strip).min(16);
            let (m0, m1) = (lanes_avx2(sw.min(8)), lanes_avx2(sw.saturating_sub(8)));
            let at = block + strip;
            // SAFETY (all loads and stores below): lanes are read and written through
            // `m0` and `m1`, which cover outputs `at .. at + sw`, below `outputs` (and
            // columns `strip .. strip + sw` of the panel, below `width`); rows of `x` and
            // `out` are the 4 given.
            let (b0, b1) = unsafe {
                (
                    _mm256_maskload_ps(bias.as_ptr().add(at), m0),
                    // (`wrapping_add`: with 8 or fewer outputs left, `m1` reads nothing, from
                    // an address that may lie past the buffer.)
                    _mm256_maskload_ps(bias.as_ptr().wrapping_add(at + 8), m1),
                )
            };
            let mut acc = [[b0, b1]; 4];
            if sw == 16 {
                for i in 0..inputs {
                    let row = unsafe { panel.add(i * width + strip) };
                    let (w0, w1) = unsafe { (_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8))) };
                    for (r, a) in acc.iter_mut().enumerate() {
                        let xb = _mm256_set1_ps(unsafe { *px.add(r * inputs + i) });
                        a[0] = _mm256_fmadd_ps(w0, xb, a[0]);
                        a[1] = _mm256_fmadd_ps(w1, xb, a[1]);
                    }
                }
            } else {
                for i in 0..inputs {
                    let row = unsafe { panel.add(i * width + strip) };
                    let (w0, w1) = unsafe {
                        (
                            _mm256_maskload_ps(row, m0),
                            _mm256_maskload_ps(row.wrapping_add(8), m1),
                        )
                    };
                    for (r, a) in acc.iter_mut().enumerate() {
                        let xb = _mm256_set1_ps(unsafe { *px.add(r * inputs + i) });
                        a[0] = _mm256_fmadd_ps(w0, xb, a[0]);
                        a[1] = _mm256_fmadd_ps(w1, xb, a[1]);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                unsafe {
                    let o = po.add(r * outputs + at);
                    _mm256_maskstore_ps(o, m0, a[0]);
                    _mm256_maskstore_ps(o.wrapping_add(8), m1, a[1]);
                }
            }
            strip += 16;
        }
        block += PANEL;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7 + seed * 3) % 13) as f32 - 6.0) * 0.1)
            .collect()
    }

    /// Every kernel this CPU runs agrees with the portable dot product at every length,
    /// tails included.
    #[test]
    fn every_kernels_dot_product_matches_the_portable_one() {
        for k in Kernel::ALL.into_iter().filter(|k| k.available()) {
            for n in 0..100 {
                let (a, b) = (data(n, 1), data(n, 2));
                let (want, got) = (dot_portable(&a, &b), dot(k, &a, &b));
                assert!(
                    (want - got).abs() <= 1e-5 * want.abs().max(1.0),
                    "{k:?} {n}: {want} {got}"
                );
            }
        }
    }

    /// Every kernel's product over packed weights equals the bias plus the portable dot
    /// products, at widths around each panel's, strip's and vector's edges and for every
    /// batch size up to 9 (4-row groups and the rows left), writes nothing past its
    /// outputs, and gives a row the same bits alone as in a batch.
    #[test]
    fn every_kernels_packed_product_matches_the_portable_dot_products() {
        for k in Kernel::ALL.into_iter().filter(|k| k.available()) {
            for outputs in [1, 7, 8, 9, 15, 16, 17, 63, 64, 65, 100, 255, 256, 257, 300] {
                if !has_packed(k, outputs) {
                    continue;
                }
                for inputs in [1, 5, 11, 64] {
                    let w = data(outputs * inputs, 3); // [out, in]
                    let mut packed = Vec::new();
                    pack(k, &w, inputs, outputs, &mut packed);
                    let bias = data(outputs, 4);
                    let x = data(9 * inputs, 5);
                    let mut alone = vec![0.0; 9 * outputs];
                    for r in 0..9 {
                        let or = &mut alone[r * outputs..(r + 1) * outputs];
                        product_packed(k, &packed, &bias, &x[r * inputs..], 1, or);
                    }
                    for r in 0..9 {
                        for o in 0..outputs {
                            let xr = &x[r * inputs..(r + 1) * inputs];
                            let want = bias[o] + dot_portable(&w[o * inputs..][..inputs], xr);
                            let got = alone[r * outputs + o];
                            assert!(
                                (want - got).abs() <= 1e-5 * want.abs().max(1.0),
                                "{k:?} {outputs}x{inputs} row {r} [{o}]: {want} {got}"
                            );
                        }
                    }
                    for n in 1..=9 {
                        // A guard past the end: nothing may be written there.
                        let mut out = vec![f32::NAN; n * outputs + 9];
                        product_packed(k, &packed, &bias, &x, n, &mut out[..n * outputs]);
                        let same = out[..n * outputs]
                            .iter()
                            .zip(&alone)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{k:?} {outputs}x{inputs}, batch {n}");
                        assert!(out[n * outputs..].iter().all(|v| v.is_nan()), "{k:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn imitate_kernel_names_a_kernel_this_cpu_runs() {
        assert_eq!(Kernel::from_name("portable"), Ok(Kernel::Portable));
        assert_eq!(Kernel::from_name(""), Ok(Kernel::best()));
        assert_eq!(Kernel::from_name("auto"), Ok(Kernel::best()));
        let e = Kernel::from_name("sse9").unwrap_err();
        assert!(e.contains("IMITATE_KERNEL=sse9: not a kernel"), "{e}");
        for k in Kernel::ALL {
            match Kernel::from_name(k.name()) {
                Ok(got) => assert!(got == k && k.available()),
                Err(e) => {
                    assert!(!k.available());
                    assert!(e.contains("this CPU cannot run it"), "{e}");
                }
            }
        }
    }
}
