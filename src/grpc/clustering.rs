//! gRPC face of the clustering runs, and the conversions of a clustering request (also the
//! parameters of a `clustering` job) in both directions.

use tonic::{Request, Response, Status};

use super::vocabulary::{ALGORITHM, DMVC_VARIANT, JULE_NEGATIVES, LINKAGE, MVEC_VIEWS, PRECISION};
use super::{
    GrpcApi, client_deadline, feature_summary_to_pb, metrics_to_pb, non_empty, pb, status,
};
use crate::cluster::dispatch::MergeReport;
use crate::cluster::jule::PeriodReport;
use crate::model::{ClusteringRun, JuleResolved, LearnedNetwork, ResolvedParams};
use crate::service::assign::{AssignAnswer, AssignRequest, Assigned};
use crate::service::{ClusterParams, ClusterRequest, FeatureRequest, UrsaError, page_request};
use crate::store::RunFilter;
use pb::clustering_service_server::ClusteringService;

/// A clustering request as the core takes it; enum values this version does not know are
/// refused naming their field.
pub(super) fn request_from_pb(r: pb::CreateClusteringRequest) -> Result<ClusterRequest, UrsaError> {
    let pb::CreateClusteringRequest {
        dataset_id,
        algorithm,
        k,
        params,
        image_set_id,
        features,
    } = r;
    let pb::ClusteringParams {
        n_init,
        max_iter,
        tol,
        seed,
        exponent,
        linkage,
        standardize,
        precision,
        views,
        draws,
        neighbours,
        eta,
        epochs,
        batch,
        learning_rate,
        gamma,
        margin,
        negatives,
        affine_clusters,
        retrain,
        variant,
    } = params.unwrap_or_default();
    let name = |v: &super::vocabulary::Vocabulary, value: i32, field: &str| {
        v.name(value, field).map(|n| n.map(str::to_string))
    };
    Ok(ClusterRequest {
        dataset_id: non_empty(dataset_id),
        image_set_id: non_empty(image_set_id),
        features: features.map(|pb::FeatureRequest { model, models }| FeatureRequest {
            model: non_empty(model),
            models,
        }),
        algorithm: ALGORITHM.required(algorithm, "algorithm")?.to_string(),
        k: i64::from(k),
        params: ClusterParams {
            n_init: n_init.map(u64::from),
            max_iter: max_iter.map(u64::from),
            tol,
            seed,
            exponent,
            linkage: name(&LINKAGE, linkage, "params.linkage")?,
            standardize,
            precision: name(&PRECISION, precision, "params.precision")?,
            views: name(&MVEC_VIEWS, views, "params.views")?,
            draws,
            neighbours,
            eta,
            epochs: epochs.map(u64::from),
            batch: batch.map(u64::from),
            learning_rate,
            gamma,
            margin,
            negatives: name(&JULE_NEGATIVES, negatives, "params.negatives")?,
            affine_clusters: affine_clusters.map(u64::from),
            retrain,
            variant: name(&DMVC_VARIANT, variant, "params.variant")?,
        },
    })
}

/// [`request_from_pb`] back (a stored job's parameters).
pub(super) fn request_to_pb(r: ClusterRequest) -> pb::CreateClusteringRequest {
    let ClusterRequest {
        dataset_id,
        image_set_id,
        features,
        algorithm,
        k,
        params,
    } = r;
    let ClusterParams {
        n_init,
        max_iter,
        tol,
        seed,
        exponent,
        linkage,
        standardize,
        precision,
        views,
        draws,
        neighbours,
        eta,
        epochs,
        batch,
        learning_rate,
        gamma,
        margin,
        negatives,
        affine_clusters,
        retrain,
        variant,
    } = params;
    let small = |v: Option<u64>| v.and_then(|n| u32::try_from(n).ok());
    pb::CreateClusteringRequest {
        dataset_id: dataset_id.unwrap_or_default(),
        image_set_id: image_set_id.unwrap_or_default(),
        features: features.map(|FeatureRequest { model, models }| pb::FeatureRequest {
            model: model.unwrap_or_default(),
            models,
        }),
        algorithm: ALGORITHM.value(Some(&algorithm)),
        k: u32::try_from(k).unwrap_or(0),
        params: Some(pb::ClusteringParams {
            n_init: n_init.and_then(|n| u32::try_from(n).ok()),
            max_iter: max_iter.and_then(|n| u32::try_from(n).ok()),
            tol,
            seed,
            exponent,
            linkage: LINKAGE.value(linkage.as_deref()),
            standardize,
            precision: PRECISION.value(precision.as_deref()),
            views: MVEC_VIEWS.value(views.as_deref()),
            draws,
            neighbours,
            eta,
            epochs: small(epochs),
            batch: small(batch),
            learning_rate,
            gamma,
            margin,
            negatives: JULE_NEGATIVES.value(negatives.as_deref()),
            affine_clusters: small(affine_clusters),
            retrain,
            variant: DMVC_VARIANT.value(variant.as_deref()),
        }),
    }
}

fn run_to_pb(r: ClusteringRun) -> pb::Clustering {
    let ClusteringRun {
        id,
        dataset_id,
        image_set_id,
        features,
        algorithm,
        k,
        status: _,
        params,
        assignments,
        metrics,
        weights,
        centroids,
        inertia,
        n_iter,
        merging,
        learned,
        timings_ms,
        created_at,
    } = r;
    pb::Clustering {
        id,
        dataset_id: dataset_id.unwrap_or_default(),
        image_set_id: image_set_id.unwrap_or_default(),
        features: features.map(feature_summary_to_pb),
        algorithm: ALGORITHM.value(Some(&algorithm)),
        k: k as u32,
        assignments: assignments.into_iter().map(|a| a as u32).collect(),
        metrics: metrics.map(metrics_to_pb),
        weights: weights.unwrap_or_default(),
        centroids: centroids
            .unwrap_or_default()
            .into_iter()
            .map(|values| pb::Row { values })
            .collect(),
        inertia,
        n_iter: n_iter.map(|n| n as u32),
        timings_ms: timings_ms.into_iter().collect(),
        params: Some(resolved_to_pb(params)),
        created_at,
        merging: merging.map(merging_to_pb),
        learned: learned.map(
            |LearnedNetwork {
                 dims,
                 network_sha256,
                 embedding_sha256,
                 embedding_dim,
             }| pb::LearnedNetwork {
                mlps: dims
                    .into_iter()
                    .map(|w| pb::LayerWidths {
                        widths: w.into_iter().map(|d| d as u32).collect(),
                    })
                    .collect(),
                network_sha256,
                embedding_sha256,
                embedding_dim: embedding_dim as u32,
            },
        ),
    }
}

fn merging_to_pb(m: MergeReport) -> pb::MergeReport {
    let MergeReport {
        initial_clusters,
        fallback_merges,
        periods,
    } = m;
    pb::MergeReport {
        initial_clusters: initial_clusters as u32,
        fallback_merges: fallback_merges as u32,
        periods: periods.into_iter().map(period_to_pb).collect(),
    }
}

/// One JULE period, in a run's merge report and in a job's period events.
pub(super) fn period_to_pb(p: PeriodReport) -> pb::JulePeriod {
    let PeriodReport {
        period,
        clusters_before,
        clusters_after,
        mean_loss,
        triplets,
        fallback_merges,
        train_ms,
        graph_ms,
        merge_ms,
    } = p;
    pb::JulePeriod {
        period: period as u32,
        clusters_before: clusters_before as u32,
        clusters_after: clusters_after as u32,
        mean_loss,
        triplets,
        fallback_merges: fallback_merges as u32,
        train_ms,
        graph_ms,
        merge_ms,
    }
}

/// The resolved parameters of a run or a sorting session.
pub(super) fn resolved_to_pb(p: ResolvedParams) -> pb::ResolvedParams {
    let ResolvedParams {
        n_init,
        max_iter,
        tol,
        seed,
        precision,
        standardize,
        exponent,
        linkage,
        views,
        models,
        draws,
        consensus,
        partitions,
        neighbours,
        jule,
    } = p;
    pb::ResolvedParams {
        n_init: n_init.map(|n| n as u64),
        max_iter: max_iter.map(|n| n as u64),
        tol,
        seed,
        precision: PRECISION.value(precision.as_deref()),
        standardize,
        exponent,
        linkage: LINKAGE.value(linkage.as_deref()),
        views: MVEC_VIEWS.value(views.as_deref()),
        models,
        draws,
        consensus,
        partitions: partitions.map(|n| n as u64),
        neighbours: neighbours.map(|n| n as u64),
        jule: jule.map(
            |JuleResolved {
                 eta,
                 epochs,
                 batch,
                 learning_rate,
                 gamma,
                 margin,
                 negatives,
                 affine_clusters,
                 retrain,
                 variant,
             }| pb::JuleParameters {
                eta,
                epochs: epochs as u32,
                batch: batch as u32,
                learning_rate,
                gamma,
                margin,
                negatives: JULE_NEGATIVES.value(Some(&negatives)),
                affine_clusters: affine_clusters as u32,
                retrain,
                variant: DMVC_VARIANT.value(variant.as_deref()),
            },
        ),
    }
}

#[tonic::async_trait]
impl ClusteringService for GrpcApi {
    async fn create_clustering(
        &self,
        request: Request<pb::CreateClusteringRequest>,
    ) -> Result<Response<pb::Clustering>, Status> {
        let deadline = client_deadline(&request);
        let request = request_from_pb(request.into_inner()).map_err(status)?;
        let run = self
            .ursa
            .create_clustering_within(request, deadline)
            .await
            .map_err(status)?;
        Ok(Response::new(run_to_pb(run)))
    }

    async fn get_clustering(
        &self,
        request: Request<pb::GetClusteringRequest>,
    ) -> Result<Response<pb::Clustering>, Status> {
        let pb::GetClusteringRequest { id } = request.into_inner();
        let run = self.ursa.get_clustering(&id).await.map_err(status)?;
        Ok(Response::new(run_to_pb(run)))
    }

    async fn list_clusterings(
        &self,
        request: Request<pb::ListClusteringsRequest>,
    ) -> Result<Response<pb::ListClusteringsResponse>, Status> {
        let pb::ListClusteringsRequest {
            dataset_id,
            image_set_id,
            page_size,
            page_token,
        } = request.into_inner();
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let filter = RunFilter {
            dataset_id: non_empty(dataset_id),
            image_set_id: non_empty(image_set_id),
        };
        let page = self
            .ursa
            .list_clusterings(filter, page)
            .await
            .map_err(status)?;
        Ok(Response::new(pb::ListClusteringsResponse {
            clusterings: page.items.into_iter().map(run_to_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn assign(
        &self,
        request: Request<pb::AssignRequest>,
    ) -> Result<Response<pb::AssignResponse>, Status> {
        let deadline = client_deadline(&request);
        let pb::AssignRequest {
            clustering_id,
            image_ids,
            rows,
        } = request.into_inner();
        let request = AssignRequest {
            image_ids,
            rows: rows.into_iter().map(|r| r.values).collect(),
        };
        let AssignAnswer {
            clustering_id,
            assignments,
        } = self
            .ursa
            .assign_to_clustering_within(&clustering_id, request, deadline)
            .await
            .map_err(status)?;
        Ok(Response::new(pb::AssignResponse {
            clustering_id,
            assignments: assignments
                .into_iter()
                .map(
                    |Assigned {
                         item,
                         cluster,
                         confidence,
                         distance,
                     }| pb::Assignment {
                        item,
                        cluster: cluster as u32,
                        confidence,
                        distance,
                    },
                )
                .collect(),
        }))
    }

    async fn get_embedding(
        &self,
        request: Request<pb::GetClusteringRequest>,
    ) -> Result<Response<pb::Embedding>, Status> {
        let pb::GetClusteringRequest { id } = request.into_inner();
        let (_, values) = self.ursa.clustering_embedding(&id).await.map_err(status)?;
        let (rows, cols) = values.dim();
        Ok(Response::new(pb::Embedding {
            clustering_id: id,
            rows: rows as u32,
            cols: cols as u32,
            values: values.iter().map(|v| *v as f32).collect(),
        }))
    }
}
