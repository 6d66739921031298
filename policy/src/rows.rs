//! Prepared training rows that grow without copying: fixed-size blocks, so appending a
//! round costs only that round's rows and the store never holds two copies of itself
//! (a `Vec` that doubles holds old and new buffers while it moves, and up to twice what
//! it needs after).

/// Rows of an input width and a target width, stored in blocks of [`Rows::BLOCK`] rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rows {
    x_width: usize,
    y_width: usize,
    blocks: Vec<(Vec<f32>, Vec<f32>)>,
    len: usize,
}

/// What training reads rows from: [`Rows`], or two flat slices ([`Flat`]).
pub trait RowSource {
    /// Rows held.
    fn rows(&self) -> usize;
    /// Input `i` and its target.
    fn row(&self, i: usize) -> (&[f32], &[f32]);
}

/// At most `cap` rows of a source, evenly strided through it (all of them when it holds
/// no more): a bounded, deterministic sample, e.g. for a validation loss whose cost must
/// not grow with the data.
pub struct Strided<'a, R: RowSource + ?Sized> {
    inner: &'a R,
    stride: usize,
    rows: usize,
}

impl<'a, R: RowSource + ?Sized> Strided<'a, R> {
    pub fn new(inner: &'a R, cap: usize) -> Self {
        let n = inner.rows();
        let stride = n.div_ceil(cap.max(1)).max(1);
        Self {
            inner,
            stride,
            rows: n.div_ceil(stride),
        }
    }
}

impl<R: RowSource + ?Sized> RowSource for Strided<'_, R> {
    fn rows(&self) -> usize {
        self.rows
    }

    fn row(&self, i: usize) -> (&[f32], &[f32]) {
        self.inner.row(i * self.stride)
    }
}

impl Rows {
    /// Rows per block (64 Ki: a reacher block is 3.4 MB).
    pub const BLOCK: usize = 1 << 16;

    pub fn new(x_width: usize, y_width: usize) -> Self {
        assert!(x_width > 0 && y_width > 0, "rows have a width");
        Self {
            x_width,
            y_width,
            blocks: Vec::new(),
            len: 0,
        }
    }

    /// Rows from flat buffers of whole rows.
    pub fn from_flat(x: &[f32], y: &[f32], x_width: usize, y_width: usize) -> Self {
        let mut r = Self::new(x_width, y_width);
        r.extend(x, y);
        r
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn widths(&self) -> (usize, usize) {
        (self.x_width, self.y_width)
    }

    /// Bytes of row data held (not counting a last block's unused capacity, which is
    /// reserved but not touched).
    pub fn bytes(&self) -> usize {
        self.len * (self.x_width + self.y_width) * 4
    }

    /// Appends whole rows (`x.len() / x_width` of them, matching `y`).
    pub fn extend(&mut self, mut x: &[f32], mut y: &[f32]) {
        let n = x.len() / self.x_width;
        assert_eq!(x.len(), n * self.x_width, "whole input rows");
        assert_eq!(y.len(), n * self.y_width, "one target row per input row");
        while !x.is_empty() {
            // A block is full at BLOCK rows (not at its capacity, which a clone shrinks).
            let full = Self::BLOCK * self.x_width;
            if self.blocks.last().is_none_or(|(bx, _)| bx.len() == full) {
                self.blocks.push((
                    Vec::with_capacity(Self::BLOCK * self.x_width),
                    Vec::with_capacity(Self::BLOCK * self.y_width),
                ));
            }
            let (bx, by) = self.blocks.last_mut().expect("a block with room");
            let room = Self::BLOCK - bx.len() / self.x_width;
            let take = room.min(x.len() / self.x_width);
            bx.extend_from_slice(&x[..take * self.x_width]);
            by.extend_from_slice(&y[..take * self.y_width]);
            x = &x[take * self.x_width..];
            y = &y[take * self.y_width..];
            self.len += take;
        }
    }
}

impl RowSource for Rows {
    fn rows(&self) -> usize {
        self.len
    }

    fn row(&self, i: usize) -> (&[f32], &[f32]) {
        let (bx, by) = &self.blocks[i / Self::BLOCK];
        let j = i % Self::BLOCK;
        (
            &bx[j * self.x_width..(j + 1) * self.x_width],
            &by[j * self.y_width..(j + 1) * self.y_width],
        )
    }
}

/// Two flat slices of whole rows, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct Flat<'a> {
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub x_width: usize,
    pub y_width: usize,
}

impl RowSource for Flat<'_> {
    fn rows(&self) -> usize {
        self.x.len() / self.x_width
    }

    fn row(&self, i: usize) -> (&[f32], &[f32]) {
        (
            &self.x[i * self.x_width..(i + 1) * self.x_width],
            &self.y[i * self.y_width..(i + 1) * self.y_width],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_across_blocks_read_back_in_order() {
        let n = Rows::BLOCK + Rows::BLOCK / 2 + 3;
        let x: Vec<f32> = (0..n * 2).map(|v| v as f32).collect();
        let y: Vec<f32> = (0..n).map(|v| -(v as f32)).collect();
        let mut r = Rows::new(2, 1);
        // Appended in uneven pieces, as rounds arrive.
        let cuts = [0, 7, Rows::BLOCK - 1, Rows::BLOCK + 5, n];
        for w in cuts.windows(2) {
            r.extend(&x[w[0] * 2..w[1] * 2], &y[w[0]..w[1]]);
        }
        assert_eq!(r.len(), n);
        assert_eq!(r.blocks.len(), 2);
        // A clone (whose blocks' capacity is their length) grows the same way.
        let mut c = Rows::new(2, 1);
        c.extend(&x[..14], &y[..7]);
        let mut c = c.clone();
        c.extend(&x[14..40], &y[7..20]);
        assert_eq!(c.blocks.len(), 1);
        assert_eq!(c.row(19).1, &[-19.0]);
        for i in [0, 1, Rows::BLOCK - 1, Rows::BLOCK, n - 1] {
            let (a, b) = r.row(i);
            assert_eq!(a, &x[i * 2..i * 2 + 2]);
            assert_eq!(b, &[-(i as f32)]);
        }
        let flat = Flat {
            x: &x,
            y: &y,
            x_width: 2,
            y_width: 1,
        };
        for source in [&r as &dyn RowSource, &flat] {
            let all: Vec<f32> = (0..source.rows())
                .flat_map(|i| source.row(i).0.to_vec())
                .collect();
            assert_eq!(all, x);
            let s = Strided::new(source, 1000);
            assert!(s.rows() <= 1000 && s.rows() > 900, "{}", s.rows());
            let stride = n.div_ceil(1000);
            assert_eq!(s.row(3).1, &[-((3 * stride) as f32)]);
            assert_eq!(Strided::new(source, n + 5).rows(), n);
        }
    }
}
