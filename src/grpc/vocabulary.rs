//! The proto enums whose values the core knows by name (`ward`, `mvec-pictures`, `iiwa14`):
//! one table per enum, read in both directions, so that a name is written once per face.
//! The core still owns which names exist and what they mean; a test checks each table
//! against the proto enum and the core's lists.

use super::pb;
use crate::service::UrsaError;

/// A proto enum and the core's name of each of its values but 0 (unspecified).
pub(crate) struct Vocabulary {
    /// What the values are, for messages ("linkage").
    pub what: &'static str,
    pub values: &'static [(i32, &'static str)],
    /// Whether an `i32` is a value of the proto enum (for the test).
    #[cfg_attr(not(test), allow(dead_code))]
    pub defined: fn(i32) -> bool,
}

impl Vocabulary {
    /// The core's name of `value`: None for unspecified (the core's default applies); a value
    /// this version does not know is refused naming `field`.
    pub fn name(&self, value: i32, field: &str) -> Result<Option<&'static str>, UrsaError> {
        if value == 0 {
            return Ok(None);
        }
        self.values
            .iter()
            .find(|(v, _)| *v == value)
            .map(|(_, name)| Some(*name))
            .ok_or_else(|| UrsaError::invalid(field, format!("unknown {} {value}", self.what)))
    }

    /// [`Vocabulary::name`] for a value that must be given.
    pub fn required(&self, value: i32, field: &str) -> Result<&'static str, UrsaError> {
        self.name(value, field)?
            .ok_or_else(|| UrsaError::invalid(field, format!("needs a {}", self.what)))
    }

    /// The proto value of a core name; unspecified for none (or a name the proto lacks).
    pub fn value(&self, name: Option<&str>) -> i32 {
        name.and_then(|n| self.values.iter().find(|(_, v)| *v == n))
            .map_or(0, |(value, _)| *value)
    }
}

pub(crate) const ALGORITHM: Vocabulary = Vocabulary {
    what: "algorithm",
    values: &[
        (pb::ClusteringAlgorithm::Kmeans as i32, "kmeans"),
        (pb::ClusteringAlgorithm::GrKmeans as i32, "gr-kmeans"),
        (pb::ClusteringAlgorithm::CvKmeans as i32, "cv-kmeans"),
        (
            pb::ClusteringAlgorithm::Agglomerative as i32,
            "agglomerative",
        ),
        (pb::ClusteringAlgorithm::Gdl as i32, "gdl"),
        (pb::ClusteringAlgorithm::Jule as i32, "jule"),
        (pb::ClusteringAlgorithm::Mvec as i32, "mvec"),
        (pb::ClusteringAlgorithm::Dmvc as i32, "dmvc"),
    ],
    defined: |v| pb::ClusteringAlgorithm::try_from(v).is_ok(),
};

pub(crate) const JULE_NEGATIVES: Vocabulary = Vocabulary {
    what: "negative scheme",
    values: &[
        (pb::JuleNegatives::Any as i32, "any"),
        (pb::JuleNegatives::Affine as i32, "affine"),
    ],
    defined: |v| pb::JuleNegatives::try_from(v).is_ok(),
};

pub(crate) const DMVC_VARIANT: Vocabulary = Vocabulary {
    what: "dmvc variant",
    values: &[
        (pb::DmvcVariant::Mvnet as i32, "mvnet"),
        (pb::DmvcVariant::MvnetFix as i32, "mvnet-fix"),
        (pb::DmvcVariant::Cc as i32, "cc"),
        (pb::DmvcVariant::Views as i32, "views"),
    ],
    defined: |v| pb::DmvcVariant::try_from(v).is_ok(),
};

pub(crate) const LINKAGE: Vocabulary = Vocabulary {
    what: "linkage",
    values: &[
        (pb::Linkage::Ward as i32, "ward"),
        (pb::Linkage::Average as i32, "average"),
        (pb::Linkage::Complete as i32, "complete"),
        (pb::Linkage::Single as i32, "single"),
    ],
    defined: |v| pb::Linkage::try_from(v).is_ok(),
};

pub(crate) const PRECISION: Vocabulary = Vocabulary {
    what: "precision",
    values: &[
        (pb::Precision::Single as i32, "single"),
        (pb::Precision::Double as i32, "double"),
    ],
    defined: |v| pb::Precision::try_from(v).is_ok(),
};

pub(crate) const MVEC_VIEWS: Vocabulary = Vocabulary {
    what: "views",
    values: &[
        (pb::MvecViews::Models as i32, "models"),
        (pb::MvecViews::Pictures as i32, "pictures"),
        (pb::MvecViews::All as i32, "all"),
    ],
    defined: |v| pb::MvecViews::try_from(v).is_ok(),
};

pub(crate) const SORT_METHOD: Vocabulary = Vocabulary {
    what: "method",
    values: &[
        (pb::SortMethod::SingleView as i32, "single-view"),
        (pb::SortMethod::MvecPictures as i32, "mvec-pictures"),
        (pb::SortMethod::MvecModels as i32, "mvec-models"),
        (pb::SortMethod::MvecAll as i32, "mvec-all"),
        (pb::SortMethod::Dmvc as i32, "dmvc"),
    ],
    defined: |v| pb::SortMethod::try_from(v).is_ok(),
};

pub(crate) const PIPELINE_ALGORITHM: Vocabulary = Vocabulary {
    what: "pipeline algorithm",
    values: &[
        (pb::PipelineAlgorithm::Ward as i32, "ward"),
        (pb::PipelineAlgorithm::Average as i32, "average"),
        (pb::PipelineAlgorithm::Complete as i32, "complete"),
        (pb::PipelineAlgorithm::Single as i32, "single"),
        (pb::PipelineAlgorithm::Kmeans as i32, "kmeans"),
    ],
    defined: |v| pb::PipelineAlgorithm::try_from(v).is_ok(),
};

pub(crate) const SCORER_KIND: Vocabulary = Vocabulary {
    what: "scorer kind",
    values: &[
        (pb::ScorerKind::Auto as i32, "auto"),
        (pb::ScorerKind::Knn as i32, "knn"),
        (pb::ScorerKind::Mlp as i32, "mlp"),
        (pb::ScorerKind::Ensemble as i32, "ensemble"),
    ],
    defined: |v| pb::ScorerKind::try_from(v).is_ok(),
};

pub(crate) const ROBOT: Vocabulary = Vocabulary {
    what: "robot",
    values: &[
        (pb::Robot::Iiwa14 as i32, "iiwa14"),
        (pb::Robot::Ur10 as i32, "ur10"),
        (pb::Robot::Irb140 as i32, "irb140"),
    ],
    defined: |v| pb::Robot::try_from(v).is_ok(),
};

pub(crate) const COST_MODEL: Vocabulary = Vocabulary {
    what: "cost model",
    values: &[
        (
            pb::CostModel::QuadraticRegression as i32,
            "quadratic-regression",
        ),
        (pb::CostModel::StateAugmented as i32, "state-augmented"),
    ],
    defined: |v| pb::CostModel::try_from(v).is_ok(),
};

pub(crate) const POLICY_UPDATE: Vocabulary = Vocabulary {
    what: "update",
    values: &[
        (pb::PolicyUpdate::SecondOrder as i32, "second-order"),
        (pb::PolicyUpdate::FirstOrder as i32, "first-order"),
    ],
    defined: |v| pb::PolicyUpdate::try_from(v).is_ok(),
};

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [&Vocabulary; 12] = [
        &ALGORITHM,
        &DMVC_VARIANT,
        &JULE_NEGATIVES,
        &LINKAGE,
        &PRECISION,
        &MVEC_VIEWS,
        &SORT_METHOD,
        &PIPELINE_ALGORITHM,
        &SCORER_KIND,
        &ROBOT,
        &COST_MODEL,
        &POLICY_UPDATE,
    ];

    #[test]
    fn every_proto_value_has_one_name_and_back() {
        for v in ALL {
            let defined: Vec<i32> = (1..256).filter(|&x| (v.defined)(x)).collect();
            let mut listed: Vec<i32> = v.values.iter().map(|(x, _)| *x).collect();
            listed.sort();
            assert_eq!(listed, defined, "{}", v.what);
            for (value, name) in v.values {
                assert_eq!(v.name(*value, "f").unwrap(), Some(*name));
                assert_eq!(v.value(Some(name)), *value);
            }
            assert_eq!(v.name(0, "f").unwrap(), None);
            assert!(v.name(255, "f").is_err());
        }
    }

    #[test]
    fn the_names_are_the_cores() {
        let names = |v: &Vocabulary| v.values.iter().map(|(_, n)| *n).collect::<Vec<_>>();
        assert_eq!(
            names(&ALGORITHM),
            crate::service::clusterings::ALGORITHMS.to_vec()
        );
        assert_eq!(
            names(&SORT_METHOD),
            crate::sorting::SortMethod::NAMES.to_vec()
        );
        assert_eq!(
            names(&JULE_NEGATIVES),
            crate::cluster::jule::Negatives::NAMES.to_vec()
        );
        assert_eq!(
            names(&DMVC_VARIANT),
            crate::cluster::mvnet::Variant::NAMES.to_vec()
        );
        for name in names(&LINKAGE) {
            assert!(crate::cluster::agglomerative::Linkage::parse(name).is_some());
        }
        for name in names(&PIPELINE_ALGORITHM) {
            assert!(crate::semantic::small::SmallMethod::parse(name).is_some());
        }
        let learned = crate::semantic::validation::LEARNED;
        assert_eq!(names(&SCORER_KIND)[1..], learned);
        for name in names(&ROBOT) {
            assert!(crate::robot::Arm::by_name(name).is_some(), "{name}");
        }
    }
}
