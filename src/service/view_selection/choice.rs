//! Choosing a view for a stored picture, as a person reviews it: the candidates are the
//! poses at which the picture's scene was also photographed (so the chosen view has a
//! picture to show), or a grid over the half-sphere when the scene has no other posed
//! picture.

use super::{Reference, ViewScoreAnswer};
use crate::model::{ImageMetadata, ImageRecord, View};
use crate::service::views::Candidate;
use crate::service::{Ursa, UrsaError};

/// The grid's elevations and azimuth step (degrees), plus the top view.
const GRID_PHI_DEG: [f64; 6] = [0.0, 15.0, 30.0, 45.0, 60.0, 75.0];
const GRID_THETA_STEP_DEG: usize = 30;

/// The scene a picture shows: its `scene`, else its object, else its category (the
/// defaults of a view-selection set).
pub fn scene_of(m: &ImageMetadata) -> Option<String> {
    m.scene
        .clone()
        .or_else(|| m.object_id.clone())
        .or_else(|| m.label.clone())
}

pub struct ViewChoice {
    pub reference: ImageRecord,
    /// Each candidate's picture of the same scene, when the candidates are the scene's
    /// poses (in the order of `answer.scores`).
    pub pictures: Vec<Option<ImageRecord>>,
    pub answer: ViewScoreAnswer,
}

impl ViewChoice {
    /// The best-ranked candidate's picture, when it has one.
    pub fn chosen_picture(&self) -> Option<&ImageRecord> {
        let best = self.answer.scores.iter().position(|s| s.rank == 1)?;
        self.pictures.get(best)?.as_ref()
    }
}

/// Every pose of the grid over the upper half-sphere.
pub fn half_sphere_grid() -> Vec<Candidate> {
    let mut grid: Vec<Candidate> = GRID_PHI_DEG
        .iter()
        .flat_map(|&phi_deg| {
            (0..360)
                .step_by(GRID_THETA_STEP_DEG)
                .map(move |t| Candidate {
                    theta_deg: t as f64,
                    phi_deg,
                })
        })
        .collect();
    grid.push(Candidate {
        theta_deg: 0.0,
        phi_deg: 90.0,
    });
    grid
}

impl Ursa {
    /// Scores the poses of the scene of stored picture `image_id` with scorer `scorer`.
    pub async fn choose_view(&self, scorer: &str, image_id: &str) -> Result<ViewChoice, UrsaError> {
        let reference = self
            .store
            .get_image(image_id)
            .await?
            .ok_or_else(|| UrsaError::not_found("image", image_id))?;
        let scene = scene_of(&reference.metadata);
        let siblings: Vec<(Candidate, ImageRecord)> = match &scene {
            None => Vec::new(),
            Some(scene) => self
                .get_image_set(&reference.image_set_id)
                .await?
                .images
                .into_iter()
                .filter(|im| scene_of(&im.metadata).as_ref() == Some(scene))
                .filter_map(|im| match im.metadata.view {
                    Some(View::Angles {
                        theta_deg, phi_deg, ..
                    }) if phi_deg.is_finite()
                        && (0.0..=90.0).contains(&phi_deg)
                        && theta_deg.is_finite() =>
                    {
                        Some((Candidate { theta_deg, phi_deg }, im))
                    }
                    _ => None,
                })
                .collect(),
        };
        let (candidates, pictures): (Vec<Candidate>, Vec<Option<ImageRecord>>) =
            if siblings.len() >= 2 {
                siblings.into_iter().map(|(c, im)| (c, Some(im))).unzip()
            } else {
                half_sphere_grid().into_iter().map(|c| (c, None)).unzip()
            };
        let answer = self
            .score_views_of(
                scorer,
                Reference::ImageId(reference.id.clone()),
                &candidates,
            )
            .await?;
        Ok(ViewChoice {
            reference,
            pictures,
            answer,
        })
    }
}
