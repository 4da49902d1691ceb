//! One agent's actor and critic networks (seed-code §2.4) and its communication policy.

use chorus_nn::layers::{Linear, LnGru, LnMlp, WeightInit};
use chorus_nn::optim::{Adam, AdamConfig};
use chorus_nn::{Act, ParamId, Params};
use chorus_rng::Rng;

use super::MappoConfig;
use crate::error::LearnError;

/// One agent's (or the shared) networks, registered contiguously in the store.
#[derive(Clone, Debug)]
pub(super) struct Nets {
    pub(super) obs_in: LnMlp,
    pub(super) obs_rnn: LnGru,
    pub(super) act_head: LnMlp,
    pub(super) act_out: Linear,
    pub(super) joint_in: LnMlp,
    pub(super) joint_rnn: LnGru,
    pub(super) val_head: LnMlp,
    pub(super) val_out: Linear,
    pub(super) first: ParamId,
    pub(super) last: ParamId,
}

/// One agent's communication policy: `comm_in` (its context `c_comm`) and the GRU encoding
/// the received message (`c_soc`), stepped by their own optimiser (no warm-up, as the code).
#[derive(Clone, Debug)]
pub(super) struct CommNets {
    pub(super) comm_in: Option<LnMlp>,
    pub(super) comm_enc: Option<LnGru>,
    pub(super) first: ParamId,
    pub(super) last: ParamId,
}

impl Nets {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        p: &mut Params,
        name: &str,
        obs_in: usize,
        joint_in: usize,
        n_act: usize,
        head_in: usize,
        cfg: &MappoConfig,
        rng: &mut Rng,
    ) -> Nets {
        let h = cfg.hidden;
        let k = cfg.n_hidden;
        let before = p.infos().len();
        let obs_mlp = LnMlp::new(
            p,
            &format!("{name}.obs_in"),
            obs_in,
            h,
            h,
            k,
            Act::None,
            rng,
        );
        let obs_rnn = LnGru::new(p, &format!("{name}.obs_encoder"), h, h, rng);
        let act_head = LnMlp::new(
            p,
            &format!("{name}.act_head"),
            head_in,
            h,
            h,
            k,
            Act::Relu,
            rng,
        );
        let act_out = Linear::new(
            p,
            &format!("{name}.act_out"),
            h,
            n_act,
            true,
            WeightInit::Orthogonal(0.01),
            rng,
        );
        let joint_mlp = LnMlp::new(
            p,
            &format!("{name}.joint_obs_in"),
            joint_in,
            h,
            h,
            k,
            Act::None,
            rng,
        );
        let joint_rnn = LnGru::new(p, &format!("{name}.joint_obs_encoder"), h, h, rng);
        let val_head = LnMlp::new(
            p,
            &format!("{name}.val_head"),
            head_in,
            h,
            h,
            k,
            Act::Relu,
            rng,
        );
        let val_out = Linear::new(
            p,
            &format!("{name}.val_out"),
            h,
            1,
            true,
            WeightInit::Orthogonal(1.0),
            rng,
        );
        let (first, last) = (ParamId(before), ParamId(p.infos().len() - 1));
        Nets {
            obs_in: obs_mlp,
            obs_rnn,
            act_head,
            act_out,
            joint_in: joint_mlp,
            joint_rnn,
            val_head,
            val_out,
            first,
            last,
        }
    }
}

/// The first and last tensor of an LN-MLP block (registered consecutively).
pub(super) fn mlp_ids(m: &LnMlp) -> (ParamId, ParamId) {
    (m.in_norm.weight, m.out_norm.bias)
}

pub(super) fn adam_for(n: usize, lr: f64, eps: f64) -> Result<Adam, LearnError> {
    Ok(Adam::new(
        n,
        AdamConfig {
            lr,
            eps,
            ..AdamConfig::default()
        },
    )?)
}
