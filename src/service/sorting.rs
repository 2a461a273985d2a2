//! Sorting sessions and MVEC clusterings of image sets: the request rules, gathering the
//! objects and their features, running [`crate::sorting::sort_objects`] on the blocking
//! pool, and turning its indices into object ids, bins and medoid pictures.

use std::collections::BTreeMap;
use std::time::Instant;

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use super::clusterings::{ClusterParams, FeatureRequest};
use super::{ClusterRequest, JobContext, Ursa, UrsaError, elapsed_ms};
use crate::cluster::agglomerative::Linkage;
use crate::metrics::{self, Scores};
use crate::model::{
    BinSummary, ClusteringRun, FeatureSummary, ImageRecord, ObjectDecision, Page, PageRequest,
    ResolvedParams, RunStatus, SortingSession, new_id, now_rfc3339,
};
use crate::sorting::{
    AMBIGUOUS_BELOW, SortMethod, SortOutcome, SortProblem, decide_by_pictures, sort_cost,
    sort_objects,
};

/// MVEC draws when not given: the thesis' N = 1000.
pub const DEFAULT_DRAWS: u64 = 1000;
pub const MAX_DRAWS: u64 = 100_000;

/// MVEC draws, the default filled in, 1 to [`MAX_DRAWS`].
fn checked_draws(draws: Option<u64>, field: &str) -> Result<u64, UrsaError> {
    let draws = draws.unwrap_or(DEFAULT_DRAWS);
    if draws == 0 || draws > MAX_DRAWS {
        return Err(UrsaError::invalid(
            field,
            format!("must be 1 to {MAX_DRAWS}"),
        ));
    }
    Ok(draws)
}

/// The body of `POST /v1/sorting-sessions`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SortRequest {
    pub image_set_id: String,
    pub bins: i64,
    /// single-view, mvec-pictures (default), mvec-models or mvec-all.
    #[serde(default)]
    pub method: Option<String>,
    /// Feature extractors; default: the first model of the registry for single-view and
    /// mvec-pictures, every ready model for mvec-models and mvec-all.
    #[serde(default)]
    pub models: Option<Vec<String>>,
    #[serde(default)]
    pub draws: Option<u64>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// dmvc only: mvnet (default), mvnet-fix, cc or views, as `params.variant` of a dmvc
    /// clustering.
    #[serde(default)]
    pub variant: Option<String>,
    /// dmvc only: JULE's final retraining on the found clusters (default false).
    #[serde(default)]
    pub retrain: Option<bool>,
}

/// The objects of a set: their ids and the positions of their pictures in the set.
struct Objects {
    ids: Vec<String>,
    pictures: Vec<Vec<usize>>,
}

/// Groups pictures by `object_id` (in order of first appearance); every picture needs one.
fn group_by_object(images: &[ImageRecord]) -> Result<Objects, UrsaError> {
    let mut ids: Vec<String> = Vec::new();
    let mut index: BTreeMap<&str, usize> = BTreeMap::new();
    let mut pictures: Vec<Vec<usize>> = Vec::new();
    for (i, im) in images.iter().enumerate() {
        let Some(object) = im.metadata.object_id.as_deref() else {
            return Err(UrsaError::invalid(
                "image_set_id",
                format!(
                    "image {i} ({}) has no object_id; sorting needs the object of every picture",
                    im.file_name
                ),
            ));
        };
        let o = *index.entry(object).or_insert_with(|| {
            ids.push(object.to_string());
            pictures.push(Vec::new());
            ids.len() - 1
        });
        pictures[o].push(i);
    }
    Ok(Objects { ids, pictures })
}

/// Every picture its own object (MVEC over models of a set without object ids).
fn each_picture(images: &[ImageRecord]) -> Objects {
    Objects {
        ids: images.iter().map(|im| im.id.clone()).collect(),
        pictures: (0..images.len()).map(|i| vec![i]).collect(),
    }
}

/// Everything a sort needs, checked.
struct Plan {
    method: SortMethod,
    models: Vec<String>,
    bins: usize,
    draws: u64,
    seed: u64,
    /// dmvc: the variant and the retraining asked for (the run's defaults when `None`).
    variant: Option<String>,
    retrain: Option<bool>,
}

impl Plan {
    fn check_bins(&self, objects: &Objects) -> Result<(), UrsaError> {
        if self.bins > objects.ids.len() {
            return Err(UrsaError::invalid(
                "bins",
                format!(
                    "must be at most the number of objects ({}), got {}",
                    objects.ids.len(),
                    self.bins
                ),
            ));
        }
        Ok(())
    }
}

/// The result of a sort with what it ran on.
struct Sorted {
    images: Vec<ImageRecord>,
    objects: Objects,
    outcome: SortOutcome,
    features: Vec<FeatureSummary>,
    timings_ms: BTreeMap<String, f64>,
    /// The dmvc run behind the decisions, and its resolved JULE parameters.
    clustering_id: Option<String>,
    jule: Option<crate::model::JuleResolved>,
}

impl Ursa {
    pub(super) fn default_models(&self, method: SortMethod) -> Vec<String> {
        let ready: Vec<String> = self
            .models
            .list()
            .into_iter()
            .filter(|m| m.status == "ready")
            .map(|m| m.name)
            .collect();
        match method {
            SortMethod::SingleView | SortMethod::MvecPictures => {
                ready.into_iter().take(1).collect()
            }
            SortMethod::MvecModels | SortMethod::MvecAll | SortMethod::Dmvc => ready,
        }
    }

    pub(super) fn check_models(&self, models: &[String], field: &str) -> Result<(), UrsaError> {
        if models.is_empty() {
            return Err(UrsaError::invalid(
                field,
                "no model given and none is ready (GET /v1/models)",
            ));
        }
        for (i, m) in models.iter().enumerate() {
            self.models.info(m).map_err(|e| {
                UrsaError::invalid(
                    format!("{field}[{i}]"),
                    format!("{e}; GET /v1/models lists the models"),
                )
            })?;
        }
        Ok(())
    }

    fn plan(&self, r: &SortRequest) -> Result<Plan, UrsaError> {
        let name = r.method.as_deref().unwrap_or("mvec-pictures");
        let method = SortMethod::parse(name).ok_or_else(|| {
            UrsaError::invalid(
                "method",
                format!(
                    "unknown method '{name}', expected one of {}",
                    SortMethod::NAMES.join(", ")
                ),
            )
        })?;
        if r.bins < 1 {
            return Err(UrsaError::invalid(
                "bins",
                format!("must be at least 1, got {}", r.bins),
            ));
        }
        let draws = checked_draws(r.draws, "draws")?;
        if method != SortMethod::Dmvc {
            for (field, given) in [
                ("variant", r.variant.is_some()),
                ("retrain", r.retrain.is_some()),
            ] {
                if given {
                    return Err(UrsaError::invalid(
                        field,
                        format!("only method dmvc takes it, not {}", method.name()),
                    ));
                }
            }
        }
        let models = r
            .models
            .clone()
            .unwrap_or_else(|| self.default_models(method));
        self.check_models(&models, "models")?;
        Ok(Plan {
            method,
            models,
            bins: r.bins as usize,
            draws,
            seed: r.seed.unwrap_or_else(super::fresh_seed),
            variant: r.variant.clone(),
            retrain: r.retrain,
        })
    }

    /// Features of every model, then the sort on the blocking pool.
    async fn sort_set(
        &self,
        images: Vec<ImageRecord>,
        objects: Objects,
        plan: &Plan,
        ctx: &JobContext,
    ) -> Result<Sorted, UrsaError> {
        plan.check_bins(&objects)?;
        let dims = plan
            .models
            .iter()
            .map(|m| self.declared_dim(m))
            .collect::<Result<Vec<usize>, UrsaError>>()?;
        let n_objects = objects.ids.len();
        self.limits.budget.admit(
            &format!("sorting {n_objects} objects ({})", plan.method.name()),
            sort_cost(plan.method, n_objects, &dims, plan.draws),
            |limit| {
                let most = super::budget::largest_fitting(limit, |n| {
                    sort_cost(plan.method, n, &dims, plan.draws)
                });
                format!("at most {most} objects fit one sorting request")
            },
            ctx.deadline(),
        )?;
        let started = Instant::now();
        let mut views = Vec::new();
        let mut features = Vec::new();
        for model in &plan.models {
            let f = self.features_with_progress(&images, model, ctx).await?;
            features.push(f.summary);
            views.push((f.n, f.dim, f.data));
        }
        let features_ms = elapsed_ms(started);
        let permit = self
            .compute_permit_for(sort_cost(plan.method, n_objects, &dims, plan.draws))
            .await?;
        let t = Instant::now();
        let (method, bins, draws, seed) = (plan.method, plan.bins, plan.draws, plan.seed);
        let stop = ctx.interrupt();
        let (outcome, objects) = permit
            .run("sorting", move || {
                let matrices = views
                    .iter()
                    .map(|(n, d, data)| ArrayView2::from_shape((*n, *d), data))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| UrsaError::Internal(format!("feature matrix: {e}")))?;
                let problem = SortProblem {
                    views: matrices,
                    objects: objects.pictures.clone(),
                    bins,
                    method,
                    draws,
                    seed,
                    linkage: Linkage::Ward,
                    stop,
                };
                Ok::<_, UrsaError>((sort_objects(&problem)?, objects))
            })
            .await??;
        let timings_ms = BTreeMap::from([
            ("features".to_string(), features_ms),
            ("sort".to_string(), elapsed_ms(t)),
        ]);
        Ok(Sorted {
            images,
            objects,
            outcome,
            features,
            timings_ms,
            clustering_id: None,
            jule: None,
        })
    }

    /// A dmvc session's sort: a dmvc clustering run of every picture (stored, with its
    /// network, checkpointed per period inside a job), then each object decided by its
    /// pictures in the learned embedding.
    async fn dmvc_sort(
        &self,
        image_set_id: &str,
        images: Vec<ImageRecord>,
        objects: Objects,
        plan: &Plan,
        ctx: &JobContext,
    ) -> Result<Sorted, UrsaError> {
        plan.check_bins(&objects)?;
        let request = ClusterRequest {
            dataset_id: None,
            image_set_id: Some(image_set_id.to_string()),
            features: Some(FeatureRequest {
                model: None,
                models: plan.models.clone(),
            }),
            algorithm: "dmvc".into(),
            k: plan.bins as i64,
            params: ClusterParams {
                seed: Some(plan.seed),
                variant: plan.variant.clone(),
                retrain: plan.retrain,
                ..Default::default()
            },
        };
        // The run's rules are the session's: errors name the session's fields.
        let (run, embedding) = self
            .dmvc_clustering(request, ctx)
            .await
            .map_err(|e| match e {
                UrsaError::InvalidArgument { field, message } => UrsaError::InvalidArgument {
                    field: match field.as_str() {
                        "k" => "bins".to_string(),
                        f => f
                            .strip_prefix("features.")
                            .or_else(|| f.strip_prefix("params."))
                            .unwrap_or(f)
                            .to_string(),
                    },
                    message,
                },
                other => other,
            })?;
        if run.assignments.len() != images.len() {
            return Err(UrsaError::Aborted(format!(
                "image set {image_set_id} changed while its pictures were clustered \
                 ({} pictures, then {}); sort it again",
                images.len(),
                run.assignments.len()
            )));
        }
        let cost = sort_cost(SortMethod::Dmvc, objects.ids.len(), &[embedding.ncols()], 1);
        let permit = self.compute_permit_for(cost).await?;
        let t = Instant::now();
        let (labels, pictures, bins) =
            (run.assignments.clone(), objects.pictures.clone(), plan.bins);
        let outcome = permit
            .run("sorting", move || {
                decide_by_pictures(&labels, &pictures, bins, embedding.view())
                    .map_err(UrsaError::from)
            })
            .await??;
        let mut timings_ms = run.timings_ms.clone();
        timings_ms.insert("decide".into(), elapsed_ms(t));
        timings_ms.remove("total");
        let sorted = Sorted {
            images,
            objects,
            outcome,
            features: run.features.into_iter().collect(),
            timings_ms,
            clustering_id: Some(run.id),
            jule: run.params.jule.clone(),
        };
        Ok(sorted)
    }

    pub async fn create_sorting_session(
        &self,
        r: SortRequest,
    ) -> Result<SortingSession, UrsaError> {
        self.create_sorting_session_within(r, None).await
    }

    /// [`Ursa::create_sorting_session`] within the client's deadline when it gave one.
    pub async fn create_sorting_session_within(
        &self,
        r: SortRequest,
        client_deadline: Option<std::time::Duration>,
    ) -> Result<SortingSession, UrsaError> {
        let ctx = JobContext::with_deadline(self.limits.budget.deadline(client_deadline));
        let result = self.create_sorting_session_with(r, &ctx).await;
        self.settle(&ctx, result).await
    }

    pub async fn create_sorting_session_with(
        &self,
        r: SortRequest,
        ctx: &JobContext,
    ) -> Result<SortingSession, UrsaError> {
        let started = Instant::now();
        let plan = self.plan(&r)?;
        let images = self.pictures_of(&r.image_set_id).await?;
        let objects = group_by_object(&images)?;
        let sorted = if plan.method == SortMethod::Dmvc {
            self.dmvc_sort(&r.image_set_id, images, objects, &plan, ctx)
                .await?
        } else {
            self.sort_set(images, objects, &plan, ctx).await?
        };
        let session = session_from(r.image_set_id, &plan, sorted, started);
        self.store.insert_sorting_session(&session).await?;
        tracing::info!(id = %session.id, method = %session.method, objects = session.objects.len(), "sorting session finished");
        Ok(session)
    }

    pub async fn get_sorting_session(&self, id: &str) -> Result<SortingSession, UrsaError> {
        self.store
            .get_sorting_session(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("sorting session", id))
    }

    pub async fn list_sorting_sessions(
        &self,
        image_set_id: Option<&str>,
        page: PageRequest,
    ) -> Result<Page<SortingSession>, UrsaError> {
        Ok(self
            .store
            .list_sorting_sessions(image_set_id, &page)
            .await?)
    }

    /// `"algorithm": "mvec"` in `POST /v1/clusterings`: MVEC over `features.models`
    /// (`params.views` = models, the default), over the pictures of each `object_id`
    /// (pictures) or both (all); one assignment per picture, the bin of its object.
    pub(super) async fn mvec_clustering(
        &self,
        request: ClusterRequest,
        ctx: &JobContext,
    ) -> Result<ClusteringRun, UrsaError> {
        let started = Instant::now();
        let p = &request.params;
        super::clusterings::reject_unused(p, "mvec", &["seed", "views", "draws"])?;
        let Some(set_id) = request.image_set_id.clone() else {
            return Err(UrsaError::invalid(
                "algorithm",
                "mvec clusters image sets (image_set_id)",
            ));
        };
        let method = match p.views.as_deref().unwrap_or("models") {
            "models" => SortMethod::MvecModels,
            "pictures" => SortMethod::MvecPictures,
            "all" => SortMethod::MvecAll,
            other => {
                return Err(UrsaError::invalid(
                    "params.views",
                    format!("unknown views '{other}', expected models, pictures or all"),
                ));
            }
        };
        let models: Vec<String> = match request.features.as_ref().map(|f| f.names()) {
            Some(names) if !names.is_empty() => names.into_iter().map(str::to_string).collect(),
            _ => self.default_models(method),
        };
        self.check_models(&models, "features.models")?;
        let draws = checked_draws(p.draws, "params.draws")?;
        if request.k < 1 {
            return Err(UrsaError::invalid("k", "must be at least 1"));
        }
        let plan = Plan {
            method,
            models,
            bins: request.k as usize,
            draws,
            seed: p.seed.unwrap_or_else(super::fresh_seed),
            variant: None,
            retrain: None,
        };
        let images = self.pictures_of(&set_id).await?;
        let objects = match method {
            SortMethod::MvecModels => each_picture(&images),
            _ => group_by_object(&images)?,
        };
        let sorted = self.sort_set(images, objects, &plan, ctx).await?;
        let mut assignments = vec![0; sorted.images.len()];
        for (o, pics) in sorted.objects.pictures.iter().enumerate() {
            for &i in pics {
                assignments[i] = sorted.outcome.bins[o];
            }
        }
        let labels = super::features::image_labels(&sorted.images);
        let metrics = labels.map(|l| Scores::compute(&metrics::encode(&l), &assignments));
        let mut timings_ms = sorted.timings_ms;
        timings_ms.insert("total".into(), elapsed_ms(started));
        let run = ClusteringRun {
            id: new_id(),
            dataset_id: None,
            image_set_id: Some(set_id),
            features: sorted.features.first().cloned(),
            algorithm: "mvec".into(),
            k: plan.bins,
            status: RunStatus::Finished,
            params: ResolvedParams {
                views: Some(p.views.as_deref().unwrap_or("models").to_string()),
                models: plan.models.clone(),
                draws: Some(if method == SortMethod::MvecModels {
                    1
                } else {
                    plan.draws
                }),
                seed: Some(plan.seed),
                consensus: Some("average linkage on 1 - co-association".into()),
                partitions: Some(sorted.outcome.partitions as usize),
                ..Default::default()
            },
            assignments,
            metrics,
            weights: None,
            centroids: None,
            inertia: None,
            n_iter: None,
            merging: None,
            learned: None,
            timings_ms,
            created_at: now_rfc3339(),
        };
        self.store.insert_run(&run).await?;
        Ok(run)
    }
}

/// The most frequent of `labels`, ties to the first in alphabetical order.
fn majority<'a>(labels: impl Iterator<Item = &'a str>) -> Option<String> {
    let mut counts: std::collections::BTreeMap<&str, usize> = Default::default();
    for l in labels {
        *counts.entry(l).or_default() += 1;
    }
    let top = counts.values().copied().max()?;
    counts
        .into_iter()
        .find(|&(_, c)| c == top)
        .map(|(l, _)| l.to_string())
}

/// The stored session: indices turned into ids, labels and metrics added.
fn session_from(image_set_id: String, plan: &Plan, s: Sorted, started: Instant) -> SortingSession {
    let Sorted {
        images,
        objects,
        outcome,
        features,
        mut timings_ms,
        clustering_id,
        jule,
    } = s;
    let labels: Vec<Option<String>> = objects
        .pictures
        .iter()
        .map(|pics| pics.iter().find_map(|&i| images[i].metadata.label.clone()))
        .collect();
    let decisions: Vec<ObjectDecision> = objects
        .ids
        .iter()
        .enumerate()
        .map(|(o, id)| ObjectDecision {
            object_id: id.clone(),
            bin: outcome.bins[o],
            confidence: outcome.confidence[o],
            ambiguous: outcome.confidence[o] < AMBIGUOUS_BELOW,
            n_pictures: objects.pictures[o].len(),
            label: labels[o].clone(),
        })
        .collect();
    let bins = (0..plan.bins)
        .map(|b| {
            let members = || decisions.iter().filter(move |d| d.bin == b);
            BinSummary {
                bin: b,
                medoid_image_id: images[outcome.medoids[b]].id.clone(),
                object_ids: members().map(|d| d.object_id.clone()).collect(),
                majority_label: majority(members().filter_map(|d| d.label.as_deref())),
            }
        })
        .collect();
    let metrics = labels
        .iter()
        .cloned()
        .collect::<Option<Vec<String>>>()
        .map(|l| Scores::compute(&metrics::encode(&l), &outcome.bins));
    timings_ms.insert("total".into(), elapsed_ms(started));
    SortingSession {
        id: new_id(),
        image_set_id,
        method: plan.method.name().into(),
        n_bins: plan.bins,
        params: ResolvedParams {
            models: plan.models.clone(),
            draws: (plan.method != SortMethod::Dmvc).then_some(plan.draws),
            seed: Some(plan.seed),
            jule,
            ..Default::default()
        },
        objects: decisions,
        bins,
        metrics,
        features,
        partitions: outcome.partitions,
        timings_ms,
        created_at: now_rfc3339(),
        clustering_id,
    }
}
