//! The COCO summary: pycocotools' `summarize()` statistics plus per-category AP.

use std::fmt;

use serde::Serialize;

use super::dataset::CocoDataset;
use super::eval::{Accumulation, IouType};

/// One line of pycocotools' summary.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SummaryStat {
    /// `"AP"` (average precision) or `"AR"` (average recall).
    pub kind: &'static str,
    /// A single IoU threshold, or `None` for the mean over all of them.
    pub iou_threshold: Option<f64>,
    pub area: String,
    pub max_detections: usize,
    /// -1 when no category has ground truth in this setting.
    pub value: f64,
}

/// AP of one category at IoU 0.50:0.95, all areas, the largest detection limit.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CategoryAp {
    pub category_id: i64,
    pub name: String,
    /// -1 when the category has no ground truth.
    pub ap: f64,
}

/// Everything `dissect vision eval` reports.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub iou_type: &'static str,
    /// First and last IoU threshold, the range averaged over where a statistic has none.
    pub iou_range: [f64; 2],
    /// 12 statistics (10 for keypoints) in pycocotools' order.
    pub stats: Vec<SummaryStat>,
    pub per_category: Vec<CategoryAp>,
}

impl Summary {
    /// Just the numbers, in pycocotools' `stats` order.
    pub fn values(&self) -> Vec<f64> {
        self.stats.iter().map(|s| s.value).collect()
    }
}

/// Mean of the entries that are not -1, or -1 when there are none (`np.mean(s[s > -1])`).
fn mean_of_present(values: impl Iterator<Item = f64>) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values.filter(|&v| v > -1.0) {
        sum += v;
        n += 1;
    }
    if n == 0 {
        -1.0
    } else {
        sum / n as f64
    }
}

impl Accumulation {
    /// One statistic: AP (`ap == true`) or AR, at one IoU threshold or averaged over all.
    pub fn statistic(&self, ap: bool, iou_threshold: Option<f64>, area: &str, max_detections: usize) -> f64 {
        let p = &self.params;
        let ts: Vec<usize> = (0..p.iou_thresholds.len())
            .filter(|&t| iou_threshold.is_none_or(|x| p.iou_thresholds[t] == x))
            .collect();
        let areas: Vec<usize> = (0..p.area_ranges.len())
            .filter(|&a| p.area_ranges[a].label == area)
            .collect();
        let ms: Vec<usize> = (0..p.max_detections.len())
            .filter(|&m| p.max_detections[m] == max_detections)
            .collect();
        let k_n = self.category_ids.len();
        let mut values = Vec::new();
        for &t in &ts {
            for k in 0..k_n {
                for &a in &areas {
                    for &m in &ms {
                        if ap {
                            values.extend((0..p.recall_thresholds.len()).map(|r| self.precision_at(t, r, k, a, m)));
                        } else {
                            values.push(self.recall_at(t, k, a, m));
                        }
                    }
                }
            }
        }
        mean_of_present(values.into_iter())
    }

    /// AP of category index `k` at all IoU thresholds, area "all", the largest detection limit.
    pub fn category_ap(&self, k: usize) -> f64 {
        let p = &self.params;
        let Some(a) = p.area_ranges.iter().position(|r| r.label == "all") else {
            return -1.0;
        };
        let m = p.max_detections.len() - 1;
        let mut values = Vec::new();
        for t in 0..p.iou_thresholds.len() {
            for r in 0..p.recall_thresholds.len() {
                values.push(self.precision_at(t, r, k, a, m));
            }
        }
        mean_of_present(values.into_iter())
    }

    /// The summary statistics in pycocotools' order, and per-category AP; `gt` names the
    /// categories.
    pub fn summarize(&self, gt: &CocoDataset) -> Summary {
        let p = &self.params;
        let md = |i: usize| p.max_detections[i.min(p.max_detections.len() - 1)];
        let specs: Vec<(bool, Option<f64>, &str, usize)> = match p.iou_type {
            IouType::Keypoints => vec![
                (true, None, "all", 20),
                (true, Some(0.5), "all", 20),
                (true, Some(0.75), "all", 20),
                (true, None, "medium", 20),
                (true, None, "large", 20),
                (false, None, "all", 20),
                (false, Some(0.5), "all", 20),
                (false, Some(0.75), "all", 20),
                (false, None, "medium", 20),
                (false, None, "large", 20),
            ],
            _ => vec![
                (true, None, "all", md(2)),
                (true, Some(0.5), "all", md(2)),
                (true, Some(0.75), "all", md(2)),
                (true, None, "small", md(2)),
                (true, None, "medium", md(2)),
                (true, None, "large", md(2)),
                (false, None, "all", md(0)),
                (false, None, "all", md(1)),
                (false, None, "all", md(2)),
                (false, None, "small", md(2)),
                (false, None, "medium", md(2)),
                (false, None, "large", md(2)),
            ],
        };
        let stats = specs
            .into_iter()
            .map(|(ap, iou, area, m)| SummaryStat {
                kind: if ap { "AP" } else { "AR" },
                iou_threshold: iou,
                area: area.to_string(),
                max_detections: m,
                value: self.statistic(ap, iou, area, m),
            })
            .collect();
        let names = gt.category_index();
        let per_category = self
            .category_ids
            .iter()
            .enumerate()
            .map(|(k, &id)| CategoryAp {
                category_id: id,
                name: names.get(&id).map_or_else(String::new, |c| c.name.clone()),
                ap: self.category_ap(k),
            })
            .collect();
        let iou_range = [
            p.iou_thresholds.first().copied().unwrap_or(f64::NAN),
            p.iou_thresholds.last().copied().unwrap_or(f64::NAN),
        ];
        Summary {
            iou_type: p.iou_type.name(),
            iou_range,
            stats,
            per_category,
        }
    }
}

impl fmt::Display for Summary {
    /// pycocotools' printout, then one line per category.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for s in &self.stats {
            let title = if s.kind == "AP" {
                "Average Precision"
            } else {
                "Average Recall"
            };
            let iou = match s.iou_threshold {
                Some(t) => format!("{t:.2}"),
                None => format!("{:.2}:{:.2}", self.iou_range[0], self.iou_range[1]),
            };
            writeln!(
                f,
                " {title:<18} ({}) @[ IoU={iou:<9} | area={:>6} | maxDets={:>3} ] = {:.3}",
                s.kind, s.area, s.max_detections, s.value
            )?;
        }
        for c in &self.per_category {
            writeln!(f, " AP {:<18} = {:.3}", c.name, c.ap)?;
        }
        Ok(())
    }
}
