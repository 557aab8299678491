//! What the model names, typed: its classes ([`Class`]) and an instrument's keypoints
//! ([`InstrumentPoints`], each an [`ImagePoint`]).

use crate::coco::Keypoint;

/// A per-pixel class, in the network's output order (`class as usize` is its plane): nothing,
/// the four tissues, the three instruments. Names are the datasets' COCO category names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Class {
    /// No tissue and no instrument.
    Background = 0,
    ChickenMeat,
    ChickenSkin,
    PigLiver,
    PigGallbladder,
    /// Large needle driver (forceps).
    Lnd,
    /// Fenestrated bipolar forceps.
    Fbf,
    /// Permanent cautery hook.
    Pch,
}

impl Class {
    /// Every class, in output order.
    pub const ALL: [Class; 8] = [
        Class::Background,
        Class::ChickenMeat,
        Class::ChickenSkin,
        Class::PigLiver,
        Class::PigGallbladder,
        Class::Lnd,
        Class::Fbf,
        Class::Pch,
    ];
    /// The instruments, in output order.
    pub const INSTRUMENTS: [Class; 3] = [Class::Lnd, Class::Fbf, Class::Pch];

    /// The COCO category name (`"none"` for the background).
    pub const fn name(self) -> &'static str {
        super::CLASS_NAMES[self as usize]
    }

    /// The class of a COCO category name (the background has none).
    pub fn from_name(name: &str) -> Option<Class> {
        Class::ALL[1..].iter().copied().find(|c| c.name() == name)
    }

    /// The class of an output plane index.
    pub fn from_index(index: usize) -> Option<Class> {
        Class::ALL.get(index).copied()
    }

    /// Whether it is one of the four tissues.
    pub const fn is_tissue(self) -> bool {
        matches!(
            self,
            Class::ChickenMeat | Class::ChickenSkin | Class::PigLiver | Class::PigGallbladder
        )
    }

    /// Whether it is one of the three instruments.
    pub const fn is_instrument(self) -> bool {
        matches!(self, Class::Lnd | Class::Fbf | Class::Pch)
    }

    /// Whether its `tip_left` and `tip_right` are named by their side in the image (the
    /// forceps' two jaws look alike, so datasets name the jaw tip on the left looking along
    /// the shaft towards the tip `TipLeft`, what an image can tell; a mirrored image swaps
    /// them), not physically (the hook's tip and bend).
    pub const fn jaws_are_named_by_side(self) -> bool {
        matches!(self, Class::Lnd | Class::Fbf)
    }
}

impl std::fmt::Display for Class {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A point the model places in the image, with how sure it is of it.
///
/// Pixel convention (the one of every result of [`super::infer`], COCO's keypoint one, as the
/// renderer writes its keypoints): pixel `(u, v)`, column `u` and row `v` from the top left,
/// has its centre at `x = u`, `y = v`; a box `[x, y, w, h]` holds the pixels `x..x + w` and
/// `y..y + h`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImagePoint {
    pub x: f64,
    pub y: f64,
    /// In 0..1: the instrument stage's probability that the point lies within a keypoint-map
    /// cell of here (0 where it was not read).
    pub confidence: f64,
}

impl ImagePoint {
    /// As a COCO keypoint (`v` is the confidence).
    pub fn to_coco(self) -> Keypoint {
        Keypoint {
            x: self.x,
            y: self.y,
            v: self.confidence,
        }
    }

    /// From a COCO keypoint (`v` taken for the confidence).
    pub(crate) fn from_coco(k: &Keypoint) -> Self {
        Self {
            x: k.x,
            y: k.y,
            confidence: k.v,
        }
    }
}

/// An instrument's five keypoints, by name (the datasets' `TipLeft`, `TipRight`, `TipCenter`,
/// `Edge`, `Head`, in that order in COCO files).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct InstrumentPoints {
    /// The forceps' jaw tip on the left looking along the shaft towards the tip (from `edge`
    /// to `tip_centre`); the hook's working tip ([`InstrumentPoints::hook_tip`]).
    pub tip_left: ImagePoint,
    /// The forceps' other jaw tip; the hook's bend ([`InstrumentPoints::hook_bend`]).
    pub tip_right: ImagePoint,
    /// The end effector's centre, where the jaws or the hook leave the wrist.
    pub tip_centre: ImagePoint,
    /// The shaft's end at the wrist.
    pub edge: ImagePoint,
    /// A point on the shaft behind `edge`.
    pub head: ImagePoint,
}

impl InstrumentPoints {
    /// The dataset indices of `tip_left` and `tip_right`: the forceps' jaw tips, which
    /// [`Class::jaws_are_named_by_side`] says are matched either way.
    pub const TIP_PAIR: [usize; 2] = [0, 1];

    /// The hook's working tip.
    pub fn hook_tip(&self) -> ImagePoint {
        self.tip_left
    }

    /// The hook's bend.
    pub fn hook_bend(&self) -> ImagePoint {
        self.tip_right
    }

    /// The five in dataset order.
    pub fn to_array(&self) -> [ImagePoint; 5] {
        [self.tip_left, self.tip_right, self.tip_centre, self.edge, self.head]
    }

    /// From five points in dataset order.
    pub fn from_array([tip_left, tip_right, tip_centre, edge, head]: [ImagePoint; 5]) -> Self {
        Self {
            tip_left,
            tip_right,
            tip_centre,
            edge,
            head,
        }
    }

    /// As COCO keypoints, in dataset order.
    pub fn to_coco(&self) -> [Keypoint; 5] {
        self.to_array().map(ImagePoint::to_coco)
    }

    /// From COCO keypoints in dataset order.
    pub(crate) fn from_coco(keypoints: &[Keypoint; 5]) -> Self {
        Self::from_array(keypoints.each_ref().map(ImagePoint::from_coco))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_are_the_output_planes_in_order_and_read_by_their_names() {
        for (index, class) in Class::ALL.into_iter().enumerate() {
            assert_eq!(class as usize, index);
            assert_eq!(Class::from_index(index), Some(class));
            assert_eq!(class.name(), super::super::CLASS_NAMES[index]);
            assert_eq!(class.is_instrument(), super::super::is_instrument(index));
            assert_eq!(
                class.jaws_are_named_by_side(),
                super::super::jaws_are_named_by_side(index)
            );
        }
        assert_eq!(Class::from_name("PCH"), Some(Class::Pch));
        assert_eq!(Class::from_name("pig_liver"), Some(Class::PigLiver));
        assert_eq!(Class::from_name("none"), None, "the background is no category");
        assert_eq!(Class::from_index(8), None);
        assert!(Class::INSTRUMENTS.iter().all(|c| c.is_instrument() && !c.is_tissue()));
        assert_eq!(Class::ALL.iter().filter(|c| c.is_tissue()).count(), 4);
    }

    #[test]
    fn points_keep_the_dataset_order_and_the_hooks_names() {
        let p = |x: f64| ImagePoint {
            x,
            y: -x,
            confidence: x / 10.0,
        };
        let points = InstrumentPoints::from_array([p(1.0), p(2.0), p(3.0), p(4.0), p(5.0)]);
        assert_eq!(points.edge, p(4.0));
        assert_eq!((points.hook_tip(), points.hook_bend()), (p(1.0), p(2.0)));
        let coco = points.to_coco();
        assert_eq!((coco[2].x, coco[2].y, coco[2].v), (3.0, -3.0, 0.3));
        assert_eq!(InstrumentPoints::from_coco(&coco), points);
    }
}
