//! The events of a job's log, typed.

use super::super::pb;
use super::results::{result_to_pb, selector_row_to_pb, sweep_row_to_pb};
use crate::model::{JobEvent, JobKind};
use crate::service::UrsaError;
use crate::service::job_records::{EventData, PeriodEvent, StatusChange};

/// An event of a job of `kind`, typed.
pub(in crate::grpc) fn event_to_pb(kind: JobKind, e: JobEvent) -> Result<pb::JobEvent, UrsaError> {
    use pb::job_event::Data;
    let data = match EventData::of(kind, &e)? {
        EventData::Status {
            status,
            change,
            result,
        } => {
            let StatusChange {
                attempt,
                worker,
                previous_attempt,
                reason,
                error,
            } = change;
            Data::Status(pb::StatusChange {
                status: super::super::jobs::status_to_pb(status).into(),
                attempt,
                worker: worker.unwrap_or_default(),
                previous_attempt: previous_attempt.unwrap_or_default(),
                reason: reason.unwrap_or_default(),
                error: error.unwrap_or_default(),
                result: result.map(|r| result_to_pb(*r)),
            })
        }
        EventData::Progress { progress, message } => {
            Data::Progress(pb::Progress { progress, message })
        }
        EventData::Note(note) => Data::Note(note),
        EventData::Iteration(it) => {
            Data::Iteration(super::super::trajectories::iteration_to_pb(it))
        }
        EventData::SweepRow(row) => Data::SweepRow(sweep_row_to_pb(row)),
        EventData::ScorerFold { fold, rows } => Data::ScorerFold(pb::ScorerFold {
            fold: fold as u64,
            rows: rows.into_iter().map(selector_row_to_pb).collect(),
        }),
        EventData::Shutdown(reason) => Data::Shutdown(reason),
        EventData::JulePeriod(PeriodEvent {
            stage,
            periods,
            epochs,
            report,
        }) => Data::JulePeriod(pb::JulePeriodEvent {
            stage,
            planned_periods: periods as u32,
            epochs: epochs as u32,
            period: Some(super::super::clustering::period_to_pb(report)),
        }),
    };
    Ok(pb::JobEvent {
        seq: e.seq,
        at: e.at,
        data: Some(data),
    })
}
