//! Which bin each object goes to (thesis chapter 5): the objects on the table, each seen in
//! one or more pictures, each picture described by one or more feature extractors ("views"),
//! are grouped into `bins` with a single-view clustering or one of the MVEC variants of
//! [`crate::cluster::ensemble`], and each decision gets a confidence and each bin a
//! representative picture. Pure: feature matrices in, decisions out.

use ndarray::{ArrayView2, Axis};

use crate::cluster::ClusterError;
use crate::cluster::agglomerative::{AgglomerativeParams, Linkage};
use crate::cluster::dense::pairwise_sq_distances;
use crate::cluster::ensemble::{confidences, one_picture_per_object, picture_draws};
use crate::work::{Cost, Stop};

/// How the partitions behind a decision are generated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortMethod {
    /// One picture per object (drawn with the seed), the first model, one clustering.
    SingleView,
    /// MVEC over pictures (section 5.4.2): `draws` draws of one picture per object.
    MvecPictures,
    /// MVEC over feature extractors (section 4.2.4): one picture per object, each model.
    MvecModels,
    /// Both: every draw clustered with every model.
    MvecAll,
    /// Deep multi-view clustering of every picture over the models (thesis 4.3.3.2), each
    /// object then decided by its pictures ([`decide_by_pictures`]). The networks are
    /// trained by the service's deep-clustering runs, not by [`sort_objects`].
    Dmvc,
}

impl SortMethod {
    pub const NAMES: [&'static str; 5] = [
        "single-view",
        "mvec-pictures",
        "mvec-models",
        "mvec-all",
        "dmvc",
    ];

    pub fn parse(name: &str) -> Option<SortMethod> {
        Some(match name {
            "single-view" => SortMethod::SingleView,
            "mvec-pictures" => SortMethod::MvecPictures,
            "mvec-models" => SortMethod::MvecModels,
            "mvec-all" => SortMethod::MvecAll,
            "dmvc" => SortMethod::Dmvc,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            SortMethod::SingleView => "single-view",
            SortMethod::MvecPictures => "mvec-pictures",
            SortMethod::MvecModels => "mvec-models",
            SortMethod::MvecAll => "mvec-all",
            SortMethod::Dmvc => "dmvc",
        }
    }

    fn draws(self, draws: u64) -> u64 {
        match self {
            SortMethod::SingleView | SortMethod::MvecModels | SortMethod::Dmvc => 1,
            SortMethod::MvecPictures | SortMethod::MvecAll => draws.max(1),
        }
    }
}

/// A sorting problem: `views[m]` holds model m's features of every picture (same rows in
/// every view), `objects[o]` the pictures of object o.
pub struct SortProblem<'a> {
    pub views: Vec<ArrayView2<'a, f64>>,
    pub objects: Vec<Vec<usize>>,
    pub bins: usize,
    pub method: SortMethod,
    pub draws: u64,
    pub seed: u64,
    /// Linkage of the per-view clusterings (ward, scikit-learn's default, in the thesis).
    pub linkage: Linkage,
    /// Checked before each draw's clusterings.
    pub stop: Stop,
}

/// The decisions: per object its bin and confidence, per bin its medoid picture.
#[derive(Debug, Clone, PartialEq)]
pub struct SortOutcome {
    pub bins: Vec<usize>,
    pub confidence: Vec<f64>,
    pub medoids: Vec<usize>,
    /// Partitions behind the consensus (1 for single-view).
    pub partitions: u32,
}

/// Below this confidence a decision is flagged ambiguous. For MVEC: the share of draws in
/// which the object was grouped with its bin mates exceeds the share with the next-best
/// bin's members by less than half of all draws (a ratio of the two shares flagged the
/// tools' misplaced objects worse: README, "What confidence means").
pub const AMBIGUOUS_BELOW: f64 = 0.5;

fn cluster_pictures(
    view: ArrayView2<f64>,
    picked: &[usize],
    bins: usize,
    linkage: Linkage,
) -> Result<Vec<usize>, ClusterError> {
    let x = view.select(Axis(0), picked);
    AgglomerativeParams { k: bins, linkage }.fit(x.view())
}

/// Peak memory and least arithmetic of sorting `objects` objects whose pictures have
/// `dims[m]` features in view m: per worker thread a co-association accumulator and one
/// ward working matrix, then the consensus' distance matrix.
pub fn sort_cost(method: SortMethod, objects: usize, dims: &[usize], draws: u64) -> Cost {
    let n = objects as f64;
    let threads = rayon::current_num_threads() as f64;
    let used: &[usize] = match method {
        SortMethod::SingleView | SortMethod::MvecPictures => &dims[..dims.len().min(1)],
        SortMethod::MvecModels | SortMethod::MvecAll | SortMethod::Dmvc => dims,
    };
    let widest = used.iter().copied().max().unwrap_or(0);
    let draws = method.draws(draws) as f64;
    let per_thread = Cost::values(n * n / 2.0, 4)
        .plus(crate::cluster::agglomerative::AgglomerativeParams::cost(
            objects, widest,
        ))
        .plus(Cost::values(n * widest as f64, 8));
    let consensus = Cost::values(n * n / 2.0, 4).plus(Cost::values(n * n, 8));
    let work: f64 = used
        .iter()
        .map(|&d| crate::cluster::agglomerative::AgglomerativeParams::cost(objects, d).flops)
        .sum();
    per_thread
        .times(threads)
        .then(consensus)
        .plus(Cost::flops(work * draws + n * n * draws / 2.0))
}

/// Runs the problem. Errors: no views or objects, more bins than objects, bad features.
pub fn sort_objects(p: &SortProblem) -> Result<SortOutcome, ClusterError> {
    let n = p.objects.len();
    if p.views.is_empty() || n == 0 {
        return Err(ClusterError::EmptyData);
    }
    if p.bins < 1 || p.bins > n {
        return Err(ClusterError::InvalidK {
            k: p.bins,
            n_items: n,
        });
    }
    let views: &[ArrayView2<f64>] = match p.method {
        SortMethod::SingleView | SortMethod::MvecPictures => &p.views[..1],
        SortMethod::MvecModels | SortMethod::MvecAll => &p.views,
        SortMethod::Dmvc => {
            return Err(ClusterError::InvalidParam {
                name: "method",
                rule: "an ensemble method (dmvc clusters every picture by deep multi-view \
                       clustering, then decide_by_pictures decides)",
                value: "dmvc".into(),
            });
        }
    };
    // Each draw of one picture per object is clustered in every view used.
    let co = picture_draws(&p.objects, p.method.draws(p.draws), p.seed, |picked, _| {
        p.stop.check()?;
        views
            .iter()
            .map(|v| cluster_pictures(*v, picked, p.bins, p.linkage))
            .collect()
    })?;
    let bins = if co.partitions() == 1 {
        // A single partition: its consensus is itself.
        single_partition(p, views[0])?
    } else {
        co.consensus(p.bins)?
    };
    let confidence = if co.partitions() == 1 {
        silhouettes(views[0], &first_pictures(p), &bins)
    } else {
        confidences(&co, &bins)
    };
    let medoids = medoid_pictures(views[0], &p.objects, &bins, p.bins);
    Ok(SortOutcome {
        bins,
        confidence,
        medoids,
        partitions: co.partitions(),
    })
}

/// The decisions from a clustering of every picture into `bins` (`labels[i]` of picture
/// i, as deep multi-view clustering gives them): an object goes to the bin most of its
/// pictures are in (a tie to the lower bin). Its confidence is, as MVEC's, the share of its
/// pictures in that bin minus the share in the next-best one; for an object seen in one
/// picture it is the silhouette of that picture among one picture per object in `view`
/// (the learned embedding), as a single-view decision's. A bin's medoid is the medoid of
/// the pictures clustered into it, so a bin no object's majority chose still has one.
pub fn decide_by_pictures(
    labels: &[usize],
    objects: &[Vec<usize>],
    bins: usize,
    view: ArrayView2<f64>,
) -> Result<SortOutcome, ClusterError> {
    let n = view.nrows();
    if objects.is_empty() || n == 0 || objects.iter().any(|p| p.is_empty()) {
        return Err(ClusterError::EmptyData);
    }
    if labels.len() != n || labels.iter().any(|&l| l >= bins) {
        return Err(ClusterError::InvalidParam {
            name: "labels",
            rule: "one bin below `bins` per row of the view",
            value: format!("{} labels for {n} rows", labels.len()),
        });
    }
    if let Some(&i) = objects.iter().flatten().find(|&&i| i >= n) {
        return Err(ClusterError::InvalidParam {
            name: "objects",
            rule: "picture indices below the rows of the view",
            value: i.to_string(),
        });
    }
    let mut decided = Vec::with_capacity(objects.len());
    let mut confidence = Vec::with_capacity(objects.len());
    for pictures in objects {
        let mut votes = vec![0usize; bins];
        for &i in pictures {
            votes[labels[i]] += 1;
        }
        let bin = (0..bins)
            .max_by_key(|&b| (votes[b], std::cmp::Reverse(b)))
            .unwrap_or(0);
        let runner_up = (0..bins)
            .filter(|&b| b != bin)
            .map(|b| votes[b])
            .max()
            .unwrap_or(0);
        decided.push(bin);
        confidence.push((votes[bin] - runner_up) as f64 / pictures.len().max(1) as f64);
    }
    if objects.iter().any(|p| p.len() == 1) {
        let picked: Vec<usize> = objects.iter().map(|p| p[0]).collect();
        let single = silhouettes(view, &picked, &decided);
        for (o, pictures) in objects.iter().enumerate() {
            if pictures.len() == 1 {
                confidence[o] = single[o];
            }
        }
    }
    let each: Vec<Vec<usize>> = (0..n).map(|i| vec![i]).collect();
    let medoids = medoid_pictures(view, &each, labels, bins);
    Ok(SortOutcome {
        bins: decided,
        confidence,
        medoids,
        partitions: 1,
    })
}

/// The pictures a single-view decision uses: one per object, drawn with the problem's seed
/// (the same pictures as draw 0 of [`picture_draws`]).
fn first_pictures(p: &SortProblem) -> Vec<usize> {
    one_picture_per_object(&p.objects, p.seed)
}

fn single_partition(p: &SortProblem, view: ArrayView2<f64>) -> Result<Vec<usize>, ClusterError> {
    cluster_pictures(view, &first_pictures(p), p.bins, p.linkage)
}

/// Silhouette of each object (Euclidean, on the chosen pictures), in [-1, 1]: the confidence
/// of a single-view decision, where there is no ensemble to count agreements in.
fn silhouettes(view: ArrayView2<f64>, picked: &[usize], labels: &[usize]) -> Vec<f64> {
    let x = view.select(Axis(0), picked);
    let d = pairwise_sq_distances(x.view()).mapv(|v| v.max(0.0).sqrt());
    let k = labels.iter().copied().max().map_or(0, |m| m + 1);
    (0..labels.len())
        .map(|i| {
            let mut sum = vec![0.0; k];
            let mut count = vec![0usize; k];
            for j in (0..labels.len()).filter(|&j| j != i) {
                sum[labels[j]] += d[[i, j]];
                count[labels[j]] += 1;
            }
            if count[labels[i]] == 0 {
                return 0.0; // scikit-learn's convention for singletons
            }
            let a = sum[labels[i]] / count[labels[i]] as f64;
            let b = (0..k)
                .filter(|&c| c != labels[i] && count[c] > 0)
                .map(|c| sum[c] / count[c] as f64)
                .fold(f64::INFINITY, f64::min);
            if !b.is_finite() || a.max(b) == 0.0 {
                0.0
            } else {
                (b - a) / a.max(b)
            }
        })
        .collect()
}

/// For each bin, the picture (among all pictures of its objects) with the smallest summed
/// distance to the bin's other pictures, in the first view.
fn medoid_pictures(
    view: ArrayView2<f64>,
    objects: &[Vec<usize>],
    bins: &[usize],
    k: usize,
) -> Vec<usize> {
    (0..k)
        .map(|b| {
            let members: Vec<usize> = objects
                .iter()
                .zip(bins)
                .filter(|&(_, &bin)| bin == b)
                .flat_map(|(pics, _)| pics.iter().copied())
                .collect();
            let x = view.select(Axis(0), &members);
            let d = pairwise_sq_distances(x.view());
            let best = (0..members.len())
                .min_by(|&i, &j| {
                    let si: f64 = d.row(i).iter().map(|v| v.max(0.0).sqrt()).sum();
                    let sj: f64 = d.row(j).iter().map(|v| v.max(0.0).sqrt()).sum();
                    si.total_cmp(&sj)
                })
                .unwrap_or(0);
            members.get(best).copied().unwrap_or(0)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    /// Three classes of two objects, each object seen in three pictures; one picture of each
    /// object of class 0 is an outlier that looks like class 2.
    fn problem() -> (Array2<f64>, Vec<Vec<usize>>, Vec<usize>) {
        let centres = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let mut rows = Vec::new();
        let mut objects = Vec::new();
        let mut classes = Vec::new();
        for (c, centre) in centres.iter().enumerate() {
            for o in 0..2 {
                let mut pics = Vec::new();
                for j in 0..3 {
                    let jitter = 0.3 * (o as f64 + j as f64);
                    let outlier = c == 0 && j == 2;
                    let base = if outlier { centres[2] } else { *centre };
                    pics.push(rows.len());
                    rows.push([base[0] + jitter, base[1] - jitter]);
                }
                objects.push(pics);
                classes.push(c);
            }
        }
        let x = Array2::from_shape_vec((rows.len(), 2), rows.concat()).unwrap();
        (x, objects, classes)
    }

    #[test]
    fn mvec_over_pictures_outvotes_a_bad_picture() {
        let (x, objects, classes) = problem();
        let p = SortProblem {
            views: vec![x.view()],
            objects,
            bins: 3,
            method: SortMethod::MvecPictures,
            draws: 200,
            seed: 3,
            linkage: Linkage::Ward,
            stop: Stop::never(),
        };
        let out = sort_objects(&p).unwrap();
        assert_eq!(out.partitions, 200);
        assert_eq!(crate::metrics::nmi(&classes, &out.bins), 1.0);
        // Class 0 objects were sometimes drawn through their outlier picture: less sure.
        assert!(
            out.confidence[0] < out.confidence[2],
            "{:?}",
            out.confidence
        );
        assert!(out.confidence[2] > 0.9);
        // The medoid of each bin is a picture of one of its objects.
        for (b, &m) in out.medoids.iter().enumerate() {
            let owner = p.objects.iter().position(|pics| pics.contains(&m)).unwrap();
            assert_eq!(out.bins[owner], b);
        }
        assert_eq!(sort_objects(&p).unwrap(), out, "same seed, same decision");
    }

    #[test]
    fn single_view_and_model_ensembles_and_bad_problems() {
        let (x, objects, _) = problem();
        let shifted = x.mapv(|v| v * 2.0 + 1.0);
        let mut p = SortProblem {
            views: vec![x.view(), shifted.view()],
            objects,
            bins: 3,
            method: SortMethod::SingleView,
            draws: 10,
            seed: 1,
            linkage: Linkage::Ward,
            stop: Stop::never(),
        };
        let single = sort_objects(&p).unwrap();
        assert_eq!(single.partitions, 1);
        assert!(single.confidence.iter().all(|c| (-1.0..=1.0).contains(c)));
        p.method = SortMethod::MvecModels;
        assert_eq!(sort_objects(&p).unwrap().partitions, 2);
        p.method = SortMethod::MvecAll;
        assert_eq!(sort_objects(&p).unwrap().partitions, 20);
        p.bins = 7;
        assert!(matches!(
            sort_objects(&p),
            Err(ClusterError::InvalidK { .. })
        ));
        p.bins = 0;
        assert!(sort_objects(&p).is_err());
    }

    #[test]
    fn pictures_decide_their_object_by_majority() {
        let (x, mut objects, classes) = problem();
        // Each picture clustered by its class, the outlier pictures (class 0, j = 2) into
        // bin 2; one more object seen once, near class 1.
        let mut labels: Vec<usize> = (0..x.nrows())
            .map(|i| {
                if i % 3 == 2 && i < 6 {
                    2
                } else {
                    classes[i / 3]
                }
            })
            .collect();
        let mut rows = x.clone().into_raw_vec_and_offset().0;
        rows.extend([10.5, 0.5]);
        let x = Array2::from_shape_vec((x.nrows() + 1, 2), rows).unwrap();
        labels.push(1);
        objects.push(vec![x.nrows() - 1]);
        let out = decide_by_pictures(&labels, &objects, 3, x.view()).unwrap();
        let mut expected = classes.clone();
        expected.push(1);
        assert_eq!(out.bins, expected);
        // Two of three pictures agree on class 0 objects, all three elsewhere.
        assert!((out.confidence[0] - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(out.confidence[2], 1.0);
        // The object seen once gets its silhouette, high near its class.
        assert!(out.confidence[6] > 0.5 && out.confidence[6] <= 1.0);
        for (b, &m) in out.medoids.iter().enumerate() {
            assert_eq!(labels[m], b);
        }
        // A tie goes to the lower bin, with no confidence.
        let tie = decide_by_pictures(&[0, 1], &[vec![0, 1]], 2, x.slice(ndarray::s![..2, ..]));
        let tie = tie.unwrap();
        assert_eq!((tie.bins[0], tie.confidence[0]), (0, 0.0));
        // Labels that do not fit are refused, not indexed.
        assert!(decide_by_pictures(&labels[1..], &objects, 3, x.view()).is_err());
        assert!(decide_by_pictures(&labels, &objects, 2, x.view()).is_err());
        assert!(decide_by_pictures(&labels, &[vec![]], 3, x.view()).is_err());
        assert!(decide_by_pictures(&labels, &[vec![99]], 3, x.view()).is_err());
    }
}
