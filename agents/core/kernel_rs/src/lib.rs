//! The particle filter's per-particle passes, fused: each particle is read and written once per pass instead of
//! once per numpy call (agents/core/kernel.py is the Python side and says when these are used).
//!
//! Determinism: every function gives the same bits on every x86-64. The loops are written branch-free for the
//! compiler to vectorise; an AVX2 copy of each is chosen at run time (`is_x86_feature_detected`), never at build
//! time, so a wheel built on one machine runs on any other. Rust never contracts a multiply and an add into an
//! FMA and never reassociates float arithmetic, so the AVX2 and the baseline (SSE2) copies round alike; the
//! reductions keep [`LANES`] partial sums whatever the vector width.
//!
//! `log`, `sin` and `cos` are the Cephes single-precision polynomials (about 1 ulp on their ranges), written
//! here so that they vectorise: the platform's libm calls would not.

use numpy::ndarray::{s, Axis};
use numpy::{PyReadonlyArray1, PyReadonlyArray3, PyReadwriteArray3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;

/// ln(x) for a normal x > 0, x <= 1 here (the sign bit is ignored and 0 gives about -88; Cephes `logf`: x = m 2^e, m in [sqrt(1/2), sqrt(2)), a degree-9 polynomial in m - 1).
#[inline(always)]
fn ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let e0 = ((bits >> 23) & 0xff) as i32 - 126;
    let m0 = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000); // [0.5, 1)
    let small = m0 < SQRT_HALF;
    let e = (e0 - small as i32) as f32;
    let m = if small { m0 + m0 } else { m0 } - 1.0;
    let z = m * m;
    let mut p = 7.037_683_6e-2 * m - 1.151_461_0e-1;
    p = p * m + 1.167_699_9e-1;
    p = p * m - 1.242_014_1e-1;
    p = p * m + 1.424_932_3e-1;
    p = p * m - 1.666_805_8e-1;
    p = p * m + 2.000_071_4e-1;
    p = p * m - 2.499_999_4e-1;
    p = p * m + 3.333_333_1e-1;
    let mut y = p * m * z;
    y += -2.121_944_4e-4 * e;
    y += -0.5 * z;
    (m + y) + 0.693_359_4 * e
}

/// (cos, sin) of 2 pi `turns` for `turns` in [0, 1] (a float32 uniform): reduced exactly in quarter turns, then
/// the Cephes `sinf` / `cosf` polynomials on [-pi/4, pi/4].
#[inline(always)]
fn cos_sin_turns(turns: f32) -> (f32, f32) {
    let t = 4.0 * turns; // exact
    // the nearest quarter turn: floor(t + 0.5), t + 0.5 in [0.5, 4.5] (rounded near 4, which truncation does not
    // mind); `as` saturates (NaN -> 0) outside the domain instead of being undefined
    let n = (t + 0.5) as i32;
    let x = (t - n as f32) * std::f32::consts::FRAC_PI_2; // t - n is exact, in [-0.5, 0.5]
    let z = x * x;
    let sin = ((-1.951_529_6e-4 * z + 8.332_161e-3) * z - 1.666_665_5e-1) * z * x + x;
    let cos = ((2.443_315_7e-5 * z - 1.388_731_6e-3) * z + 4.166_664_6e-2) * z * z - 0.5 * z + 1.0;
    // quadrant q: (cos, sin) of x + q pi/2 = (c, s), (-s, c), (-c, -s), (s, -c)
    let q = (n & 3) as u32;
    let swap = q & 1 == 1;
    let (a, b) = if swap { (sin, cos) } else { (cos, sin) };
    let cos_sign = ((q + 1) & 2) << 30;
    let sin_sign = (q & 2) << 30;
    (f32::from_bits(a.to_bits() ^ cos_sign), f32::from_bits(b.to_bits() ^ sin_sign))
}

/// One row of Box-Muller and the move: qx += cos(2 pi phi) rho, qy += sin(2 pi phi) rho,
/// rho = sqrt(scale ln(1 - u)), the operations in the order of the numpy reference.
#[inline(always)]
fn walk_row(qx: &mut [f32], qy: &mut [f32], u: &[f32], phi: &[f32], scale: f32) {
    let n = qx.len();
    let (qy, u, phi) = (&mut qy[..n], &u[..n], &phi[..n]);
    for i in 0..n {
        let rho = (ln(1.0 - u[i]) * scale).sqrt(); // 1 - u is exact for a float32 uniform, in (0, 1]
        let (c, s) = cos_sin_turns(phi[i]);
        qx[i] += c * rho;
        qy[i] += s * rho;
    }
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn walk_row_avx2(qx: &mut [f32], qy: &mut [f32], u: &[f32], phi: &[f32], scale: f32) {
    walk_row(qx, qy, u, phi, scale)
}

/// Partial sums kept apart: the reductions add in this fixed grouping on every machine.
const LANES: usize = 8;

/// One (neighbour) cloud's four weighted sums about the robot's position (ox, oy): sum w dx, sum w dy,
/// sum w dx/|d|, sum w dy/|d|, with |d| floored at 1e-9 m as the reference does.
#[inline(always)]
fn local_cloud(qx: &[f32], qy: &[f32], w: &[f32], ox: f32, oy: f32) -> [f32; 4] {
    let n = qx.len();
    let (qy, w) = (&qy[..n], &w[..n]);
    // four [f32; LANES] accumulators, each lane summing every LANES-th particle: fixed-size arrays the compiler
    // maps onto vector registers (one ymm with AVX2, two xmm without: the same sums either way)
    let mut acc = [[0.0f32; LANES]; 4];
    let lane = |x: &[f32], y: &[f32], wv: &[f32], acc: &mut [[f32; LANES]; 4]| {
        let (mut a0, mut a1, mut a2, mut a3) = (acc[0], acc[1], acc[2], acc[3]);
        for l in 0..LANES {
            let dx = x[l] - ox;
            let dy = y[l] - oy;
            let inv = 1.0 / (dx * dx + dy * dy).max(1e-18).sqrt();
            a0[l] += wv[l] * dx;
            a1[l] += wv[l] * dy;
            a2[l] += wv[l] * (dx * inv);
            a3[l] += wv[l] * (dy * inv);
        }
        *acc = [a0, a1, a2, a3];
    };
    let whole = n - n % LANES;
    for i in (0..whole).step_by(LANES) {
        lane(&qx[i..i + LANES], &qy[i..i + LANES], &w[i..i + LANES], &mut acc);
    }
    if whole < n {
        // the tail padded with zero weights (adds exact zeros)
        let (mut x, mut y, mut wv) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        x[..n - whole].copy_from_slice(&qx[whole..]);
        y[..n - whole].copy_from_slice(&qy[whole..]);
        wv[..n - whole].copy_from_slice(&w[whole..]);
        lane(&x, &y, &wv, &mut acc);
    }
    // pairwise over the lanes, in a fixed order
    let mut out = [0.0f32; 4];
    for c in 0..4 {
        let a = &acc[c];
        out[c] = ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]));
    }
    out
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn local_cloud_avx2(qx: &[f32], qy: &[f32], w: &[f32], ox: f32, oy: f32) -> [f32; 4] {
    local_cloud(qx, qy, w, ox, oy)
}

/// Set by [`use_baseline`]: the tests run the baseline copies on an AVX2 machine and compare the bits.
static BASELINE_ONLY: AtomicBool = AtomicBool::new(false);

fn has_avx2() -> bool {
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    {
        !BASELINE_ONLY.load(Ordering::Relaxed) && std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
    {
        false
    }
}

fn contiguous_rows<'a>(a: &'a numpy::ndarray::ArrayView1<'a, f32>, what: &str) -> PyResult<&'a [f32]> {
    a.as_slice().ok_or_else(|| PyValueError::new_err(format!("{what}: rows must be contiguous")))
}

/// Box-Muller and the move of the prediction (Eq. 11), fused.
///
/// q: (2, R, L) float32 positions [m], changed in place; uniforms: (2, R, L) float32 in [0, 1), u = uniforms[0]
/// (for the radius) and phi = uniforms[1] (the angle, in turns); scale: (R,) float32, -2 sigma^2 per row [m^2],
/// a row whose scale is 0 is not moved. The last axis of every array must be contiguous.
#[pyfunction]
fn walk(q: PyReadwriteArray3<'_, f32>, uniforms: PyReadonlyArray3<'_, f32>, scale: PyReadonlyArray1<'_, f32>) -> PyResult<()> {
    let mut q = q;
    let mut q = q.as_array_mut();
    let uni = uniforms.as_array();
    let scale = scale.as_array();
    let (two, rows, len) = q.dim();
    if two != 2 || uni.dim() != (2, rows, len) || scale.len() != rows {
        return Err(PyValueError::new_err(format!(
            "walk: q {:?}, uniforms {:?}, scale {:?}: expected (2, R, L), (2, R, L), (R,)",
            q.shape(),
            uni.shape(),
            scale.shape()
        )));
    }
    let avx2 = has_avx2();
    let (mut qx, mut qy) = q.view_mut().split_at(Axis(0), 1);
    for r in 0..rows {
        let s = scale[r];
        if s == 0.0 {
            continue;
        }
        let mut xr = qx.slice_mut(s![0, r, ..]);
        let mut yr = qy.slice_mut(s![0, r, ..]);
        let (ur, pr) = (uni.slice(s![0, r, ..]), uni.slice(s![1, r, ..]));
        let (u, phi) = (contiguous_rows(&ur, "uniforms")?, contiguous_rows(&pr, "uniforms")?);
        let x = xr.as_slice_mut().ok_or_else(|| PyValueError::new_err("q: rows must be contiguous"))?;
        let y = yr.as_slice_mut().ok_or_else(|| PyValueError::new_err("q: rows must be contiguous"))?;
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        if avx2 {
            unsafe { walk_row_avx2(x, y, u, phi, s) };
            continue;
        }
        walk_row(x, y, u, phi, s)
    }
    Ok(())
}

/// The moments pass: per cloud (row r, slot k) the four weighted sums of [`local_cloud`].
///
/// q: (2, R*K, P) float32 positions in the odometry frame [m] (rows and slots flattened); w: (R*K, P) float32
/// weights as (1, R*K, P); origin: (2, R) float32 the robot's odometry position per row [m]; slots: K.
/// Returns (4, R*K) float32: sum w dx, sum w dy, sum w ux, sum w uy.
#[pyfunction]
fn local_sums<'py>(
    py: Python<'py>,
    q: PyReadonlyArray3<'py, f32>,
    w: PyReadonlyArray3<'py, f32>,
    origin: PyReadonlyArray3<'py, f32>,
    slots: usize,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    let q = q.as_array();
    let w = w.as_array();
    let o = origin.as_array();
    let (two, clouds, p) = q.dim();
    let rows = if slots == 0 { 0 } else { clouds / slots };
    if two != 2 || w.dim() != (1, clouds, p) || slots == 0 || rows * slots != clouds || o.dim() != (2, rows, 1) {
        return Err(PyValueError::new_err(format!(
            "local_sums: q {:?}, w {:?}, origin {:?}, slots {slots}: expected (2, R*K, P), (1, R*K, P), (2, R, 1)",
            q.shape(),
            w.shape(),
            o.shape()
        )));
    }
    let avx2 = has_avx2();
    let mut out = numpy::ndarray::Array2::<f32>::zeros((4, clouds));
    for c in 0..clouds {
        let r = c / slots;
        let (xr, yr, wr) = (q.slice(s![0, c, ..]), q.slice(s![1, c, ..]), w.slice(s![0, c, ..]));
        let (x, y, wv) = (contiguous_rows(&xr, "q")?, contiguous_rows(&yr, "q")?, contiguous_rows(&wr, "w")?);
        let (ox, oy) = (o[[0, r, 0]], o[[1, r, 0]]);
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        let m = if avx2 { unsafe { local_cloud_avx2(x, y, wv, ox, oy) } } else { local_cloud(x, y, wv, ox, oy) };
        #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
        let m = {
            let _ = avx2;
            local_cloud(x, y, wv, ox, oy)
        };
        for k in 0..4 {
            out[[k, c]] = m[k];
        }
    }
    Ok(numpy::PyArray2::from_owned_array(py, out))
}

/// The instruction set the kernel runs with here ("avx2" or "baseline"), for the benchmark's machine line.
#[pyfunction]
fn isa() -> &'static str {
    if has_avx2() {
        "avx2"
    } else {
        "baseline"
    }
}

/// Run the baseline (SSE2) copies even where AVX2 is there (`True`), or choose by the CPU again (`False`).
#[pyfunction]
fn use_baseline(on: bool) {
    BASELINE_ONLY.store(on, Ordering::Relaxed);
}

#[pymodule]
fn _kernel(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(walk, m)?)?;
    m.add_function(wrap_pyfunction!(local_sums, m)?)?;
    m.add_function(wrap_pyfunction!(isa, m)?)?;
    m.add_function(wrap_pyfunction!(use_baseline, m)?)?;
    Ok(())
}
