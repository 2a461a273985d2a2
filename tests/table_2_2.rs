//! Acceptance: the thesis Table 2.2 protocol on Iris and Wine (200 seeds) lands within 0.02
//! of scikit-learn's figures for every method. Needs ../shared/datasets/uci; skips without it.

use crate::common;

use ursa::service::{DatasetLimits, parse_csv};

#[test]
fn table_2_2_matches_scikit_learn_within_0_02() {
    for name in ["iris", "wine"] {
        let Some(path) = common::shared_dataset(&format!("uci/{name}.csv")) else {
            return;
        };
        let d = parse_csv(&std::fs::read(path).unwrap(), None)
            .unwrap()
            .validate(DatasetLimits {
                max_values: 1 << 20,
            })
            .unwrap();
        let y = ursa::metrics::encode(d.labels.as_ref().unwrap());
        let x = ndarray::Array2::from_shape_vec((d.meta.n_items, d.meta.n_features), d.features)
            .unwrap();
        let scores = ursa::eval::table_2_2(x.view(), &y, 3, 200).unwrap();
        for (s, r) in scores.iter().zip(ursa::eval::table_2_2_reference(name)) {
            eprintln!(
                "{name} {:14} PUR {:.3} (sklearn {:.3})  NMI {:.3} (sklearn {:.3})",
                s.method, s.purity, r.sklearn.0, s.nmi, r.sklearn.1
            );
            assert!(
                (s.purity - r.sklearn.0).abs() <= 0.02,
                "{name} {} purity {}",
                s.method,
                s.purity
            );
            assert!(
                (s.nmi - r.sklearn.1).abs() <= 0.02,
                "{name} {} nmi {}",
                s.method,
                s.nmi
            );
        }
    }
}
