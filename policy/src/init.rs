//! Orthogonal initialisation (Saxe et al. 2014), as PPO implementations use it: a layer's
//! `[out, in]` weight matrix has orthonormal rows (or columns, whichever are fewer) times
//! a gain (CleanRL: sqrt(2) for hidden layers, 0.01 for the policy head, 1 for the value
//! head), biases zero.

use rand::Rng;
use rand_distr::StandardNormal;

/// A `rows x cols` row-major matrix with orthonormal rows (rows <= cols) or orthonormal
/// columns (rows > cols), times `gain`: modified Gram-Schmidt on a Gaussian matrix, each
/// vector's sign fixed so the result is the Q of a QR with a positive diagonal (the
/// convention of `torch.nn.init.orthogonal_`).
pub fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut impl Rng) -> Vec<f32> {
    // Orthonormalise the k = min(rows, cols) vectors of length n = max(rows, cols).
    let (k, n) = (rows.min(cols), rows.max(cols));
    let mut v: Vec<Vec<f64>> = (0..k)
        .map(|_| {
            (0..n)
                .map(|_| rng.sample::<f64, _>(StandardNormal))
                .collect()
        })
        .collect();
    for i in 0..k {
        for j in 0..i {
            let dot: f64 = v[i].iter().zip(&v[j]).map(|(a, b)| a * b).sum();
            let (head, tail) = v.split_at_mut(i);
            tail[0]
                .iter_mut()
                .zip(&head[j])
                .for_each(|(a, b)| *a -= dot * b);
        }
        let norm = v[i].iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
        v[i].iter_mut().for_each(|a| *a /= norm);
    }
    let mut out = vec![0.0f32; rows * cols];
    for (i, vec) in v.iter().enumerate() {
        for (j, &x) in vec.iter().enumerate() {
            // Vectors are rows when rows <= cols, columns otherwise.
            let at = if rows <= cols {
                i * cols + j
            } else {
                j * cols + i
            };
            out[at] = gain * x as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// W W^T = gain^2 I for a wide matrix, W^T W = gain^2 I for a tall one.
    #[test]
    fn orthogonal_matrices_are_orthogonal_times_the_gain() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (rows, cols, gain) in [
            (4usize, 11usize, 1.0f32),
            (64, 64, 2f32.sqrt()),
            (9, 3, 0.01),
        ] {
            let w = orthogonal(rows, cols, gain, &mut rng);
            let (k, wide) = (rows.min(cols), rows <= cols);
            for a in 0..k {
                for b in 0..k {
                    let dot: f32 = if wide {
                        (0..cols).map(|j| w[a * cols + j] * w[b * cols + j]).sum()
                    } else {
                        (0..rows).map(|i| w[i * cols + a] * w[i * cols + b]).sum()
                    };
                    let want = if a == b { gain * gain } else { 0.0 };
                    assert!(
                        (dot - want).abs() < 1e-4 * gain * gain + 1e-6,
                        "{rows}x{cols} ({a},{b}): {dot}"
                    );
                }
            }
        }
    }
}
