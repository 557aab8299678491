//! Nearest-neighbour queries over image points, on `kiddo`'s KD-tree.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A KD-tree over 2D points (pixels); answers with indices into the slice it was built from.
pub(crate) struct PointIndex {
    tree: Option<ImmutableKdTree<f64, 2>>,
}

impl PointIndex {
    /// `None` inside only for an empty set (or more points than `u32` counts, which an image
    /// cannot hold), so queries answer "nothing near".
    pub(crate) fn new(points: &[[f64; 2]]) -> Self {
        let tree = if points.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        Self { tree }
    }

    /// The nearest point and its distance.
    pub(crate) fn nearest(&self, p: &[f64; 2]) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let hit = tree.query(p).nearest_one::<SquaredEuclidean<f64>>().execute();
        Some((hit.item as usize, hit.distance.sqrt()))
    }

    /// Every point within `radius` (inclusive), in no particular order.
    pub(crate) fn within(&self, p: &[f64; 2], radius: f64) -> Vec<usize> {
        match &self.tree {
            Some(tree) => tree
                .query(p)
                .within::<SquaredEuclidean<f64>>(radius * radius)
                .execute()
                .into_iter()
                .map(|hit| hit.item as usize)
                .collect(),
            None => Vec::new(),
        }
    }
}
