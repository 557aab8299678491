//! Connected components: the one labeller behind the matcher's speckle filter and the
//! model's instrument and stray-tissue groups.

/// Which neighbours touch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Connectivity {
    /// Left, right, up, down.
    Four,
    /// The four plus the diagonals.
    Eight,
}

/// Components of a `width x height` grid: `labels[i]` is 0 where pixel `i` is no member,
/// else its component's number, counted from 1 in scan order; `sizes[l]` is component `l`'s
/// pixel count (`sizes[0]` is 0).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Components {
    pub labels: Vec<u32>,
    pub sizes: Vec<u32>,
}

impl Components {
    /// Number of components.
    pub fn count(&self) -> usize {
        self.sizes.len() - 1
    }
}

/// Labels the pixels where `member(i)` holds (`i = y * width + x`); two touching members are
/// in one component when `joins(i, j)` holds (use `|_, _| true` for plain masks).
///
/// ```
/// use imaging::{label_components, Connectivity};
/// // Two blobs that touch only diagonally.
/// let mask = [1, 0, 0,
///             0, 1, 1];
/// let four = label_components(3, 2, Connectivity::Four, |i| mask[i] == 1, |_, _| true);
/// assert_eq!(four.labels, [1, 0, 0, 0, 2, 2]);
/// assert_eq!(four.sizes, [0, 1, 2]);
/// let eight = label_components(3, 2, Connectivity::Eight, |i| mask[i] == 1, |_, _| true);
/// assert_eq!(eight.count(), 1);
/// ```
pub fn label_components(
    width: usize,
    height: usize,
    connectivity: Connectivity,
    member: impl Fn(usize) -> bool,
    joins: impl Fn(usize, usize) -> bool,
) -> Components {
    let n = width * height;
    let mut labels = vec![0u32; n];
    let mut sizes = vec![0u32];
    let mut stack = Vec::new();
    for start in 0..n {
        if labels[start] != 0 || !member(start) {
            continue;
        }
        let next = sizes.len() as u32;
        labels[start] = next;
        stack.push(start);
        let mut count = 0u32;
        while let Some(p) = stack.pop() {
            count += 1;
            let (x, y) = (p % width, p / width);
            let mut visit = |q: usize| {
                if labels[q] == 0 && member(q) && joins(p, q) {
                    labels[q] = next;
                    stack.push(q);
                }
            };
            let (left, right, up, down) = (x > 0, x + 1 < width, y > 0, y + 1 < height);
            if left {
                visit(p - 1);
            }
            if right {
                visit(p + 1);
            }
            if up {
                visit(p - width);
            }
            if down {
                visit(p + width);
            }
            if connectivity == Connectivity::Eight {
                if up && left {
                    visit(p - width - 1);
                }
                if up && right {
                    visit(p - width + 1);
                }
                if down && left {
                    visit(p + width - 1);
                }
                if down && right {
                    visit(p + width + 1);
                }
            }
        }
        sizes.push(count);
    }
    Components { labels, sizes }
}
