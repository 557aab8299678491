//! Nearest-neighbour queries over image points, on `kiddo`'s KD-tree.

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;

/// A KD-tree over 2D points (pixels); answers with indices into the slice it was built from.
pub(crate) struct PointIndex {
    tree: Option<ImmutableKdTree<f64, u32, 2, 32>>,
}

impl PointIndex {
    /// No tree for an empty set (kiddo needs points), so queries answer "nothing near".
    pub(crate) fn new(points: &[[f64; 2]]) -> Self {
        let tree = (!points.is_empty()).then(|| ImmutableKdTree::new_from_slice(points));
        Self { tree }
    }

    /// The nearest point and its distance.
    pub(crate) fn nearest(&self, p: &[f64; 2]) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let hit = tree.nearest_one::<SquaredEuclidean>(p);
        Some((hit.item as usize, hit.distance.sqrt()))
    }

    /// Every point within `radius` (inclusive), in no particular order.
    pub(crate) fn within(&self, p: &[f64; 2], radius: f64) -> Vec<usize> {
        match &self.tree {
            Some(tree) => tree
                .within_unsorted::<SquaredEuclidean>(p, radius * radius)
                .into_iter()
                .map(|hit| hit.item as usize)
                .collect(),
            None => Vec::new(),
        }
    }
}
