//! A clustering run as a person reviews it: its items with their labels (when the source
//! has them), the confusion matrix of clusters against classes, and each item's local
//! Fowlkes-Mallows score (thesis eq. 6.9), low for an item whose cluster and class disagree.

use super::{Ursa, UrsaError, features};
use crate::cluster::projection::principal_plane;
use crate::metrics;
use crate::model::{ClusteringRun, ImageRecord};

/// Below this local Fowlkes-Mallows score an item is shown as doubtful: fewer than half of
/// the pairs it is in agree between its cluster and its class (geometric mean).
pub const DOUBTFUL_LOCAL_FM: f64 = 0.5;

pub struct ClusteringReview {
    pub run: ClusteringRun,
    /// The pictures of an image-set run, in the order of the run's assignments (absent when
    /// the set was deleted or has changed since).
    pub pictures: Option<Vec<ImageRecord>>,
    /// Each item's label, when every item has one.
    pub labels: Option<Vec<String>>,
    /// The distinct labels, sorted: the confusion matrix's columns.
    pub classes: Vec<String>,
    /// `confusion[cluster][class]`: how many items of the class the cluster holds.
    pub confusion: Vec<Vec<usize>>,
    /// Each item's local Fowlkes-Mallows score (empty without labels).
    pub local_fm: Vec<f64>,
    /// A deep clustering run's learned embedding on its principal plane, one `[x, y]` per
    /// item (absent for the other algorithms).
    pub embedding_plane: Option<Vec<[f64; 2]>>,
}

impl Ursa {
    pub async fn review_clustering(&self, id: &str) -> Result<ClusteringReview, UrsaError> {
        let run = self.get_clustering(id).await?;
        let n = run.assignments.len();
        // A source deleted since the run leaves the run reviewable without its items.
        let (pictures, labels) = match (&run.image_set_id, &run.dataset_id) {
            (Some(set), _) => match self.get_image_set(set).await {
                Ok(set) if set.images.len() == n => {
                    let labels = features::image_labels(&set.images);
                    (Some(set.images), labels)
                }
                Ok(_) | Err(UrsaError::NotFound { .. }) => (None, None),
                Err(e) => return Err(e),
            },
            (None, Some(dataset)) => match self.get_dataset(dataset).await {
                Ok(d) => (None, d.labels.filter(|l| l.len() == n)),
                Err(UrsaError::NotFound { .. }) => (None, None),
                Err(e) => return Err(e),
            },
            (None, None) => (None, None),
        };
        let mut classes: Vec<String> = labels.iter().flatten().cloned().collect();
        classes.sort_unstable();
        classes.dedup();
        let clusters = run.assignments.iter().max().map_or(0, |m| m + 1);
        let mut confusion = vec![vec![0; classes.len()]; clusters];
        let mut local_fm = Vec::new();
        if let Some(labels) = &labels {
            for (label, &cluster) in labels.iter().zip(&run.assignments) {
                let class = classes.binary_search(label).unwrap_or(0);
                confusion[cluster][class] += 1;
            }
            local_fm = metrics::fowlkes_mallows_local(&metrics::encode(labels), &run.assignments);
        }
        let embedding_plane = self.embedding_plane(&run).await;
        Ok(ClusteringReview {
            run,
            pictures,
            labels,
            classes,
            confusion,
            local_fm,
            embedding_plane,
        })
    }

    /// The principal plane of a run's embedding, computed off the async executor. A review
    /// without it is still a review: an unreadable embedding is logged, not answered.
    async fn embedding_plane(&self, run: &ClusteringRun) -> Option<Vec<[f64; 2]>> {
        run.learned.as_ref()?;
        let values = match self.clustering_embedding(&run.id).await {
            Ok((_, values)) => values,
            Err(e) => {
                tracing::warn!(run = %run.id, error = %e, "the run's embedding cannot be read");
                return None;
            }
        };
        tokio::task::spawn_blocking(move || principal_plane(values.view()))
            .await
            .ok()
            .flatten()
    }
}
