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
//! here so that they vectorise: the platform's libm calls would not. The one float64 `cos` and `sin` per row (the
//! robot's heading, in [`moments`]) are the platform's libm's (one `sincos` call, which glibc rounds as its `cos`
//! and `sin`, the functions numpy's float64 `cos` and `sin` call): the rotation gives the numpy reference's bits
//! where numpy and the extension share that libm (a test compares them). Like the reference's, that one call
//! depends on the libm, not on the instruction set chosen here.
//!
//! A robot's own step is a batch of one: its cost is mostly the calls around the arithmetic, so the step without a
//! reading is one call ([`walk_moments`]) and the moments come back rotated and laid out for the control law.

use numpy::ndarray::{s, Axis};
use numpy::ndarray::{ArrayViewD, ArrayViewMutD};
use numpy::{PyArray, PyArray2, PyArrayDyn, PyArrayMethods, PyReadonlyArray, PyReadonlyArray1, PyReadwriteArray};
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

/// Row `r` of half `h` of a (2, R, ...) array as one slice (the row's trailing axes must be contiguous).
fn row<'a>(a: &'a ArrayViewD<'a, f32>, h: usize, r: usize, what: &str) -> PyResult<&'a [f32]> {
    a.index_axis(Axis(0), h)
        .index_axis_move(Axis(0), r)
        .to_slice()
        .ok_or_else(|| PyValueError::new_err(format!("{what}: each row's particles must be contiguous")))
}

/// The walk's -2 sigma^2 [m^2]: one for every row (a batch stepped over one dt) or one per row.
#[derive(FromPyObject)]
enum Scale<'py> {
    Rows(PyReadonlyArray1<'py, f32>),
    One(f32),
}

/// Box-Muller and the move of the prediction (Eq. 11), fused.
///
/// q: (2, R, ...) float32 positions [m], changed in place; uniforms: the same shape, float32 in [0, 1),
/// u = uniforms[0] (for the radius) and phi = uniforms[1] (the angle, in turns); scale: -2 sigma^2 [m^2], a
/// float32 for every row or (R,) float32 per row; a row whose scale is 0 is not moved. Each row's trailing axes
/// (its slots and particles, K x P) must be contiguous in every array.
#[pyfunction]
fn walk(q: &Bound<'_, PyArrayDyn<f32>>, uniforms: &Bound<'_, PyArrayDyn<f32>>, scale: Scale<'_>) -> PyResult<()> {
    let uni = readonly(uniforms, "uniforms")?;
    let mut q = readwrite(q, "q")?;
    let q = q.as_array_mut();
    let scales = check_walk(q.view(), uni.as_array(), &scale)?;
    walk_views(q, uni.as_array(), &scales);
    Ok(())
}

/// An array to read, or ValueError (not rust-numpy's panic) when it cannot be borrowed (it is being written).
fn readonly<'py, T: numpy::Element, D: numpy::ndarray::Dimension>(a: &Bound<'py, PyArray<T, D>>, what: &str) -> PyResult<PyReadonlyArray<'py, T, D>> {
    a.try_readonly().map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// An array to write, or ValueError when it is read-only or also passed as another argument.
fn readwrite<'py, T: numpy::Element, D: numpy::ndarray::Dimension>(a: &Bound<'py, PyArray<T, D>>, what: &str) -> PyResult<PyReadwriteArray<'py, T, D>> {
    a.try_readwrite().map_err(|e| PyValueError::new_err(format!("{what}: {e} (a read-only array, or one passed twice)")))
}

/// The walk's arguments checked (shapes, every moved row contiguous) before anything is written: a refused call
/// changes nothing. Returns the scale of every row.
fn check_walk(q: ArrayViewD<'_, f32>, uni: ArrayViewD<'_, f32>, scale: &Scale<'_>) -> PyResult<Vec<f32>> {
    let shape = q.shape();
    let rows = if shape.len() >= 2 { shape[1] } else { 0 };
    let scales: Vec<f32> = match scale {
        Scale::One(s) => vec![*s; rows],
        Scale::Rows(a) => a.as_array().to_vec(),
    };
    if shape.len() < 2 || shape[0] != 2 || uni.shape() != shape || scales.len() != rows {
        return Err(PyValueError::new_err(format!(
            "walk: q {:?}, uniforms {:?}, scale of {} rows: expected (2, R, ...), the same, and R",
            shape,
            uni.shape(),
            scales.len()
        )));
    }
    for (r, &s) in scales.iter().enumerate() {
        if s != 0.0 {
            for h in 0..2 {
                row(&q, h, r, "q")?;
                row(&uni, h, r, "uniforms")?;
            }
        }
    }
    Ok(scales)
}

/// Box-Muller and the move on arguments [`check_walk`] accepted.
fn walk_views(mut q: ArrayViewMutD<'_, f32>, uni: ArrayViewD<'_, f32>, scales: &[f32]) {
    let avx2 = has_avx2();
    let (mut qx, mut qy) = q.view_mut().split_at(Axis(0), 1);
    for (r, &s) in scales.iter().enumerate() {
        if s == 0.0 {
            continue;
        }
        let checked = "checked by check_walk";
        let x = qx.view_mut().index_axis_move(Axis(0), 0).index_axis_move(Axis(0), r).into_slice().expect(checked);
        let y = qy.view_mut().index_axis_move(Axis(0), 0).index_axis_move(Axis(0), r).into_slice().expect(checked);
        let (u, phi) = (row(&uni, 0, r, "uniforms").expect(checked), row(&uni, 1, r, "uniforms").expect(checked));
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        if avx2 {
            unsafe { walk_row_avx2(x, y, u, phi, s) };
            continue;
        }
        walk_row(x, y, u, phi, s)
    }
}

/// The moments the control laws need (Eq. 6 / 14), per cloud (row r, slot k): the four weighted float32 sums of
/// [`local_cloud`] about the robot's odometry position, then in float64 rotated into the robot's frame by R(-theta)
/// with the products and sums of `agents.core.geometry.rotate_pairs_to_local` (the numpy reference's, in its order).
///
/// q: (2, R, K, P) float32 positions in the odometry frame [m]; w: (R, K, P) float32 weights; odom: (R, 3) float64
/// poses [m, m, rad] (the position rounded to float32, as the reference does). The last axis must be contiguous.
/// Returns (4, R, K) float64 laid out [E px, E sin a, E cos a, E py] (px and sin a side by side, for the rendezvous
/// law's one masked sum).
#[pyfunction]
fn moments<'py>(
    py: Python<'py>,
    q: &Bound<'py, PyArrayDyn<f32>>,
    w: &Bound<'py, PyArrayDyn<f32>>,
    odom: &Bound<'py, PyArray2<f64>>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let (q, w, o) = (readonly(q, "q")?, readonly(w, "w")?, readonly(odom, "odom")?);
    check_moments(q.as_array(), w.as_array(), o.as_array())?;
    Ok(numpy::PyArray3::from_owned_array(py, rotated_sums(q.as_array(), w.as_array(), o.as_array())))
}

/// The moments' arguments checked: shapes, and every cloud's particles contiguous in q and w.
fn check_moments(q: ArrayViewD<'_, f32>, w: ArrayViewD<'_, f32>, o: numpy::ndarray::ArrayView2<'_, f64>) -> PyResult<()> {
    let (qs, ws) = (q.shape(), w.shape());
    if qs.len() != 4 || qs[0] != 2 || ws != &qs[1..] || o.dim() != (qs[1], 3) {
        return Err(PyValueError::new_err(format!(
            "moments: q {:?}, w {:?}, odom {:?}: expected (2, R, K, P), (R, K, P), (R, 3)",
            qs,
            ws,
            o.shape()
        )));
    }
    for r in 0..qs[1] {
        for k in 0..qs[2] {
            let clouds = [q.slice(s![0, r, k, ..]), q.slice(s![1, r, k, ..]), w.slice(s![r, k, ..])];
            if clouds.iter().any(|c| c.as_slice().is_none()) {
                return Err(PyValueError::new_err("moments: each cloud's particles must be contiguous"));
            }
        }
    }
    Ok(())
}

/// [`moments`] on arguments [`check_moments`] accepted: (4, R, K) float64.
fn rotated_sums(q: ArrayViewD<'_, f32>, w: ArrayViewD<'_, f32>, o: numpy::ndarray::ArrayView2<'_, f64>) -> numpy::ndarray::Array3<f64> {
    let (rows, slots) = (q.shape()[1], q.shape()[2]);
    let avx2 = has_avx2();
    let mut out = numpy::ndarray::Array3::<f64>::zeros((4, rows, slots));
    let (qx, qy) = (q.index_axis(Axis(0), 0), q.index_axis(Axis(0), 1));
    let checked = "checked by check_moments";
    for r in 0..rows {
        let (ox, oy, th) = (o[[r, 0]] as f32, o[[r, 1]] as f32, o[[r, 2]]);
        // (the compiler makes these one libm sincos call, which rounds as libm's cos and sin: numpy's here, tested)
        let (c, s) = (th.cos(), th.sin());
        for k in 0..slots {
            let (xv, yv, wv) = (qx.slice(s![r, k, ..]), qy.slice(s![r, k, ..]), w.slice(s![r, k, ..]));
            let (x, y, wc) = (xv.to_slice().expect(checked), yv.to_slice().expect(checked), wv.to_slice().expect(checked));
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            let m = if avx2 { unsafe { local_cloud_avx2(x, y, wc, ox, oy) } } else { local_cloud(x, y, wc, ox, oy) };
            #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
            let m = {
                let _ = avx2;
                local_cloud(x, y, wc, ox, oy)
            };
            let (dx, dy, ux, uy) = (m[0] as f64, m[1] as f64, m[2] as f64, m[3] as f64);
            out[[0, r, k]] = c * dx + s * dy; // E px
            out[[1, r, k]] = c * uy - s * ux; // E sin a
            out[[2, r, k]] = c * ux + s * uy; // E cos a
            out[[3, r, k]] = c * dy - s * dx; // E py
        }
    }
    out
}

/// [`walk`] then [`moments`] in one call (a step without readings: nothing happens between the two), with the same
/// numbers as the two calls; every argument is checked before q is moved (a refused call changes nothing).
#[pyfunction]
fn walk_moments<'py>(
    py: Python<'py>,
    q: &Bound<'py, PyArrayDyn<f32>>,
    uniforms: &Bound<'py, PyArrayDyn<f32>>,
    scale: Scale<'py>,
    w: &Bound<'py, PyArrayDyn<f32>>,
    odom: &Bound<'py, PyArray2<f64>>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let (uni, w, o) = (readonly(uniforms, "uniforms")?, readonly(w, "w")?, readonly(odom, "odom")?);
    let mut q = readwrite(q, "q")?;
    let mut q = q.as_array_mut();
    let scales = check_walk(q.view(), uni.as_array(), &scale)?;
    check_moments(q.view(), w.as_array(), o.as_array())?;
    walk_views(q.view_mut(), uni.as_array(), &scales);
    Ok(numpy::PyArray3::from_owned_array(py, rotated_sums(q.view(), w.as_array(), o.as_array())))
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
    m.add_function(wrap_pyfunction!(moments, m)?)?;
    m.add_function(wrap_pyfunction!(walk_moments, m)?)?;
    m.add_function(wrap_pyfunction!(isa, m)?)?;
    m.add_function(wrap_pyfunction!(use_baseline, m)?)?;
    Ok(())
}
