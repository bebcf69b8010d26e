//! The uninterrupted run the kill tests compare against: the same batches applied through the
//! library, in memory.

use std::sync::Arc;

use slamd::http::dto::*;
use slamd::sessions::{Session, StepInput};

/// The uninterrupted run: the same batches through the library, in memory.
pub(crate) struct Reference {
    pub(crate) session: Arc<Session>,
    pub(crate) applied: usize,
}

impl Reference {
    pub(crate) async fn advance(&mut self, inputs: &[Vec<StepDto>], to: usize) {
        let model = self.session.spec().robot.motion;
        while self.applied < to {
            let steps: Vec<StepInput> = inputs[self.applied]
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    s.to_domain(&slamd::sessions::Fleet::default(), 0, &model, i)
                        .expect("valid step")
                })
                .collect();
            self.session.apply(steps).await.expect("applies");
            self.applied += 1;
        }
    }

    pub(crate) fn state(&self) -> StateResponse {
        let st = self.session.state_copy(4003).expect("state");
        StateResponse {
            version: st.version,
            seq: st.seq,
            labels: st.labels,
            mean: st.mean,
            covariance: rows(&st.covariance),
        }
    }
}
