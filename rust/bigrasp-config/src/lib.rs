//! Pipeline configuration: the TOML schema, its defaults, validation and `--set` overrides.
//!
//! Every default lives in this file (the `Default` impls below); `docs/config.md`
//! lists them for users and a test keeps the two in step. Loading never
//! creates anything on disk, so a bad config leaves no run directory behind.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use bigrasp_teacher::scripted::{Preset, ScriptedTeacherConfig, TeacherConfigError};
pub use bigrasp_vlm::{VlmConfigError, VlmTeacherConfig};

/// Why a config could not be loaded. Every variant names the file and, where
/// there is one, the dotted key and what would be accepted.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read config: {source}")]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not valid TOML: {message}")]
    Syntax { file: PathBuf, message: String },
    #[error("{file}: key `{key}`: {message}")]
    Schema { file: PathBuf, key: String, message: String },
    #[error("{file}: key `{key}` = {value} is out of range; allowed: {allowed}")]
    Range { file: PathBuf, key: String, value: String, allowed: String },
    #[error("{file}: {message}")]
    Inconsistent { file: PathBuf, message: String },
    #[error("--set `{arg}`: {message}")]
    Override { arg: String, message: String },
}

/// The JAX platform the kernels run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Platform {
    /// GPU when JAX finds one, else CPU.
    #[default]
    Auto,
    Cpu,
    Gpu,
}

impl fmt::Display for Platform {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Platform::Auto => "auto",
            Platform::Cpu => "cpu",
            Platform::Gpu => "gpu",
        })
    }
}

/// A whole pipeline: `[run]`, `[task]`, `[ppo]`, `[train]`, `[eval]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    #[serde(default)]
    pub run: RunConfig,
    pub task: TaskConfig,
    #[serde(default)]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    #[serde(default)]
    pub randomization: RandomizationConfig,
    #[serde(default)]
    pub encoder: EncoderConfig,
    #[serde(default)]
    pub adaptation: AdaptationConfig,
    #[serde(default)]
    pub finetune: FinetuneConfig,
    #[serde(default)]
    pub sac: SacConfig,
    #[serde(default)]
    pub preference: PreferenceConfig,
    #[serde(default)]
    pub scripted_teacher: ScriptedTeacherConfig,
    #[serde(default)]
    pub vlm_teacher: VlmTeacherConfig,
}

/// Bi-GRASP reward learning (report 5.1-5.3, Algorithm 4) on top of the SAC base
/// policy: PEBBLE's unsupervised state-entropy pretraining, then SAC on a learned
/// reward ensemble that a teacher's preference labels train, the replay buffer
/// relabelled after every reward update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreferenceConfig {
    pub enabled: bool,
    /// Who labels the query pairs; "scripted" reads `[scripted_teacher]`.
    pub teacher: TeacherKind,
    /// Env steps of unsupervised pretraining (SAC on the k-NN state-entropy reward).
    pub pretrain_env_steps: u64,
    /// k of the k-th nearest neighbour in the state-entropy reward (self excluded).
    pub knn_k: u32,
    /// SAC iterations between query rounds (K of Algorithm 4).
    pub query_every: u32,
    /// Queries per round (M of Algorithm 4).
    pub queries_per_round: u32,
    /// Cap on queries over the whole run.
    pub max_queries: u32,
    /// Env steps per segment (1: single states, as in the report).
    pub segment_length: u32,
    /// How query pairs are drawn from the replay buffer.
    pub sampling: QuerySampling,
    /// Reward-model members (ensemble size).
    pub ensemble_size: u32,
    pub reward_hidden_sizes: Vec<u32>,
    pub reward_batch_size: u32,
    pub reward_learning_rate: f64,
    /// Most passes over the labelled pairs per reward update.
    pub reward_epochs: u32,
    /// A reward update stops after the first pass whose training accuracy exceeds this
    /// (BPref's 0.97); 1.0: always `reward_epochs` passes.
    pub reward_stop_accuracy: f64,
    /// Labelled pairs kept on the device (oldest overwritten).
    pub capacity: u32,
    /// Keep training while the teacher answers, folding labels in when they arrive.
    pub asynchronous: bool,
    /// Side of the square third-person images a looking teacher (VLM) is shown.
    pub image_size: u32,
}

impl Default for PreferenceConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            teacher: TeacherKind::Scripted,
            pretrain_env_steps: 9000,
            knn_k: 5,
            query_every: 10,
            queries_per_round: 50,
            max_queries: 2000,
            segment_length: 1,
            sampling: QuerySampling::Disagreement,
            ensemble_size: 3,
            reward_hidden_sizes: vec![128, 128, 128],
            reward_batch_size: 40,
            reward_learning_rate: 3e-4,
            reward_epochs: 50,
            reward_stop_accuracy: 0.97,
            capacity: 10_000,
            asynchronous: false,
            image_size: 512,
        }
    }
}

/// Who answers the preference queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TeacherKind {
    /// BPref's scripted teacher on ground-truth returns (`[scripted_teacher]`).
    #[default]
    Scripted,
    /// A vision-language model over an OpenAI-compatible endpoint (`[vlm_teacher]`).
    Vlm,
}

/// How query pairs are drawn from the replay buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum QuerySampling {
    Uniform,
    /// The pairs the reward ensemble disagrees on most, among 10x uniform candidates.
    #[default]
    Disagreement,
}

/// RMA adaptation phase (report Algorithm 2) after the base policy: the adapter learns
/// z_hat from the proprioception history (and wrist depth) on its own rollouts, then
/// deployment evaluations run with z_hat only, synchronous and refreshed every
/// `refresh_every` steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptationConfig {
    pub enabled: bool,
    pub total_env_steps: u64,
    /// Env steps per env per adaptation iteration.
    pub rollout_steps: u32,
    pub learning_rate: f64,
    pub num_minibatches: u32,
    pub update_epochs: u32,
    /// Feed both wrist depth images to the adapter. The adaptation and fine-tuning phases
    /// render them even where `task.depth_cameras` is false (the base phase then renders none).
    pub use_depth: bool,
    /// Steps between z_hat refreshes in the asynchronous deployment evaluation (report 4.1.5).
    pub refresh_every: u32,
    /// Adaptation iterations between deployment evaluations (0: only at the end).
    pub eval_every: u32,
    /// Where the randomisation ramp of the adapter's rollouts stands.
    pub ramp: AdaptationRamp,
}

/// The global step of report Algorithm 2's randomisation ramp during adaptation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum AdaptationRamp {
    /// Counted on from the base policy's last step: a base trained past
    /// `randomization.end_step` gives the adapter the full ranges it is deployed on.
    #[default]
    Continue,
    /// Counted from 0 again on the adaptation's own steps (the ramp replays).
    Restart,
}

impl Default for AdaptationConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            total_env_steps: 2_000_000,
            rollout_steps: 50,
            learning_rate: 3e-4,
            num_minibatches: 4,
            update_epochs: 1,
            use_depth: false,
            refresh_every: 10,
            eval_every: 10,
            ramp: AdaptationRamp::Continue,
        }
    }
}

/// RMA's optional third phase (report 4.1.5, 6.2) after adaptation: PPO fine-tunes the
/// base policy while it acts on the frozen adapter's z_hat (the adapter and the actor's
/// encoder stay as they are; the critic keeps the privileged input). `[ppo]` gives every
/// other hyperparameter; the evaluations are deployment evaluations, as adaptation's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    pub enabled: bool,
    pub total_env_steps: u64,
    /// Lower than the base phase's: the policy starts trained and should move little.
    pub learning_rate: f64,
    /// Fine-tuning iterations between deployment evaluations (0: only at the end).
    pub eval_every: u32,
    /// Episode steps between z_hat refreshes while fine-tuning (1: every step). Set to
    /// `adaptation.refresh_every` to fine-tune for the asynchronous deployment.
    pub refresh_every: u32,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        Self { enabled: false, total_env_steps: 10_000_000, learning_rate: 1e-4, eval_every: 10, refresh_every: 1 }
    }
}

/// The RMA environment encoder mu(e, s) (report 4.1.1, 4.3.5): when enabled, actor and
/// critic see z = mu(privileged vector) and PPO trains it with them (Eq. 7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    pub enabled: bool,
    /// Size of the environment embedding z.
    pub latent_size: u32,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self { enabled: false, latent_size: 8 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Prefix of the run directory name (`runs/<name>-<UTC time>` unless `--out`).
    pub name: String,
    /// Seed of every PRNG key the kernels derive.
    pub seed: u64,
    /// JAX platform: "auto", "cpu" or "gpu".
    pub platform: Platform,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { name: "run".into(), seed: 0, platform: Platform::Auto }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// Task name from `bigrasp-pipeline tasks`.
    pub name: String,
    /// Parallel training envs (one batched MJX model).
    #[serde(default = "default_num_envs")]
    pub num_envs: u32,
    /// Episode length in control steps; the task's own default when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_length: Option<u32>,
    /// Render the two wrist depth cameras (ray casting) at every step.
    #[serde(default)]
    pub depth_cameras: bool,
    /// Wrist depth image side in pixels.
    #[serde(default = "default_depth_size")]
    pub depth_size: u32,
    /// Steps of (observation, action) proprioception history kept in the env state (0: none).
    #[serde(default)]
    pub history_length: u32,
    /// Lift tasks: add the approach stage before Algorithm 3's under-contact (false: Algorithm 3 exactly).
    #[serde(default = "default_approach_reward")]
    pub approach_reward: bool,
    /// Pick Cube: the stage-2 grasp shaping (sharper right reach, closing paid inside the
    /// grasp box; `jax_kernels/envs/pick_cube.py`). false: FACTS section 1's reward exactly.
    #[serde(default)]
    pub grasp_shaping: bool,
    /// Pick Cube: observe both hands' orientations (quaternions) too, as ManiSkill's
    /// two-robot tasks observe each TCP's pose (Pick YCB always does). false: the 61-entry
    /// observation of the runs up to the forty-third session.
    #[serde(default)]
    pub tcp_orientation_obs: bool,
    /// The two-Panda gripper tasks: both arms' joints with ManiSkill's PD (stiffness 1e3,
    /// damping 1e2, force limit 100 on every joint; FACTS section 1) instead of mjx_panda's
    /// gains, whose wrist moves 2-3 times as far per action (`mjx_scenes/panda.py`). false:
    /// the physics of every run up to the forty-fourth session.
    #[serde(default)]
    pub maniskill_arm_gains: bool,
    /// Pick Cube and Pick YCB: what the reward counts as the right hand grasping the object.
    #[serde(default)]
    pub grasp_check: GraspCheck,
    /// Pick Cube and Pick YCB with PPO, training envs only: the fraction of resets that
    /// start with the object already pushed across the midline (stage 2), so the right arm
    /// practises grasps on an object at rest. Evaluation always spawns as FACTS section 1
    /// says. 0: no curriculum.
    #[serde(default)]
    pub pushed_start_fraction: f64,
    /// Pick Cube with PPO, training envs only: the fraction of resets that start one stage
    /// later still, with the right hand open around the cube (stage 3 needs only the
    /// closing), taking precedence over the pushed starts. Evaluation spawns as FACTS
    /// section 1 says.
    /// 0: no curriculum.
    #[serde(default)]
    pub pregrasp_start_fraction: f64,
    /// Pick Cube with PPO, training envs only: the fraction of resets that start with the
    /// cube already lifted in the closed right hand (stage 3: the carry and the placing are
    /// left), taking precedence over the pre-grasp and pushed starts. Evaluation spawns as
    /// FACTS section 1 says. 0: no curriculum.
    #[serde(default)]
    pub held_start_fraction: f64,
    /// Pick Cube with PPO, training envs only: the fraction of resets that start with the
    /// cube in the pushed-start box and the right arm partway (a share drawn in [0, 1]) from
    /// its home pose to a pre-grasp pose, fingers open, so that the reach to the grasp is
    /// practised from every distance. The pre-grasp and held starts take precedence over it.
    /// 0: no curriculum.
    #[serde(default)]
    pub reach_start_fraction: f64,
    /// Pick Cube, training envs only: the y range (m, low and high) of the box across the
    /// midline where the pushed, reach, pre-grasp and held starts put the cube.
    #[serde(default = "default_pushed_start_y")]
    pub pushed_start_y: [f64; 2],
}

/// The grasp flag of the handover tasks' reward (`task.grasp_check`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GraspCheck {
    /// The object pushes both pads apart: on each pad at least 0.5 N within 45 deg of the
    /// direction that opens it (ManiSkill's `is_grasping`, whose 85 deg lets a pinch on top
    /// of a round object pass; `jax_kernels/envs/two_panda.py`).
    #[default]
    ForceDirection,
    /// Both pads within 5 mm of the object, the flag of every run up to the forty-ninth
    /// session. Closed fingers pressed on top of the object meet it too, and the Pick YCB
    /// policies dragged their objects along the table so.
    PadsTouching,
}

impl fmt::Display for GraspCheck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            GraspCheck::ForceDirection => "force_direction",
            GraspCheck::PadsTouching => "pads_touching",
        })
    }
}

/// Tasks whose reward reads the grasp flag that `task.grasp_check` chooses.
pub const GRASP_CHECK_TASKS: [&str; 2] = ["two_robot_pick_cube", "two_robot_pick_ycb"];

/// Where the left arm's pushes of the thirtieth session's runs left the cube (median y 0.13).
pub const DEFAULT_PUSHED_START_Y: [f64; 2] = [0.05, 0.15];

fn default_pushed_start_y() -> [f64; 2] {
    DEFAULT_PUSHED_START_Y
}

/// Tasks whose reward has the grasp shaping that `task.grasp_shaping` switches on.
pub const GRASP_SHAPING_TASKS: [&str; 1] = ["two_robot_pick_cube"];

/// Tasks whose observation can add the hands' orientations (`task.tcp_orientation_obs`);
/// Pick YCB (and the Lift tasks built on it) and Stack Cube observe them always.
pub const TCP_ORIENTATION_TASKS: [&str; 1] = ["two_robot_pick_cube"];

/// Tasks whose arms can take ManiSkill's joint PD gains (`task.maniskill_arm_gains`): every
/// two-Panda task with grippers (the Push Box sticks move by end-effector deltas).
pub const MANISKILL_ARM_GAINS_TASKS: [&str; 5] = [
    "two_robot_pick_cube",
    "two_robot_pick_ycb",
    "two_robot_lift_ycb",
    "two_robot_stack_cube",
    "two_robot_lift_ycb_drawer",
];

/// The handover tasks whose training envs can start with the object pushed across
/// (`task.pushed_start_fraction`).
pub const PUSHED_START_TASKS: [&str; 2] = ["two_robot_pick_cube", "two_robot_pick_ycb"];

/// The task whose training envs can start with the right hand around the cube
/// (`task.pregrasp_start_fraction`) or partway along the reach to it
/// (`task.reach_start_fraction`).
pub const PREGRASP_START_TASKS: [&str; 1] = ["two_robot_pick_cube"];

/// The handover tasks whose training envs can start with the object lifted in the closed
/// right hand (`task.held_start_fraction`).
pub const HELD_START_TASKS: [&str; 2] = ["two_robot_pick_cube", "two_robot_pick_ycb"];

/// Tasks whose reward has the approach stage that `task.approach_reward` switches.
pub const APPROACH_REWARD_TASKS: [&str; 2] = ["two_robot_lift_ycb", "two_robot_lift_ycb_drawer"];

fn default_approach_reward() -> bool {
    true
}

fn default_depth_size() -> u32 {
    32
}

fn default_num_envs() -> u32 {
    2048
}

/// PPO hyperparameters (FACTS section 5 / ManiSkill's PPO baseline).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    pub rollout_steps: u32,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// ManiSkill's finite-horizon GAE: each step's lambda-return renormalised over the
    /// n-step returns that end by its episode's or the rollout's end.
    pub finite_horizon_gae: bool,
    pub clip_coef: f64,
    pub clip_value_loss: bool,
    pub learning_rate: f64,
    pub adam_eps: f64,
    pub update_epochs: u32,
    pub num_minibatches: u32,
    pub ent_coef: f64,
    /// Penalty on the policy mean beyond [-1, 1], the action box the env clips to.
    pub action_bound_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    /// Stop the epoch loop once a minibatch's approximate KL exceeds this.
    pub target_kl: f64,
    /// Adam's rate: fixed, or adapted to keep each minibatch's KL near `desired_kl`.
    pub lr_schedule: LrSchedule,
    /// The KL the adaptive schedule aims for (`lr_schedule = "adaptive_kl"` only).
    pub desired_kl: f64,
    pub normalize_advantages: bool,
    /// Hidden layer widths of actor and critic (tanh); output layer added on top.
    pub hidden_sizes: Vec<u32>,
    pub init_log_std: f64,
    /// Initial log-std of the task's gripper actions; unset: `init_log_std`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gripper_init_log_std: Option<f64>,
    pub reward_scale: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            rollout_steps: 50,
            gamma: 0.8,
            gae_lambda: 0.9,
            finite_horizon_gae: false,
            clip_coef: 0.2,
            clip_value_loss: true,
            learning_rate: 3e-4,
            adam_eps: 1e-5,
            update_epochs: 4,
            num_minibatches: 32,
            ent_coef: 0.0,
            action_bound_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: 0.1,
            lr_schedule: LrSchedule::Fixed,
            desired_kl: 0.01,
            normalize_advantages: true,
            hidden_sizes: vec![256, 256, 256],
            init_log_std: -0.5,
            gripper_init_log_std: None,
            reward_scale: 1.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Base-policy learner: PPO (`[ppo]`) or SAC (`[sac]`).
    pub algorithm: Algorithm,
    /// Training budget in env steps, rounded up to whole iterations.
    pub total_env_steps: u64,
    /// Checkpoint every this many iterations (and always after the last).
    pub checkpoint_every: u32,
    /// Skip a periodic checkpoint until this many seconds have passed since the phase's
    /// last one (0: every `checkpoint_every`). A checkpoint holds the replay buffer: on
    /// the GPU writing it took as long as 20 SAC iterations. Phase ends and stops
    /// always checkpoint.
    pub checkpoint_min_interval_s: f64,
    /// A NaN or Inf in an iteration's losses: `rollback` to the last checkpoint and go
    /// on with the learning rates scaled by `rollback_lr_factor`, or `stop` with an error.
    pub on_nonfinite: NonFinitePolicy,
    /// Rollbacks before the run stops with an error.
    pub max_rollbacks: u32,
    /// Each rollback multiplies `ppo`, `sac` and `adaptation` learning rates by this.
    pub rollback_lr_factor: f64,
    /// Fault injection for tests: poison the policy parameters with NaN after this
    /// iteration of the first phase that reaches it (0: never). Not for real runs.
    pub inject_nonfinite_at: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Ppo,
            total_env_steps: 20_000_000,
            checkpoint_every: 10,
            checkpoint_min_interval_s: 30.0,
            on_nonfinite: NonFinitePolicy::Rollback,
            max_rollbacks: 3,
            rollback_lr_factor: 0.5,
            inject_nonfinite_at: 0,
        }
    }
}

/// What a run does when its losses go non-finite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum NonFinitePolicy {
    #[default]
    Rollback,
    Stop,
}

/// PPO's learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// `ppo.learning_rate` throughout.
    #[default]
    Fixed,
    /// legged_gym / rsl_rl: before each minibatch step, divide the rate by 1.5 where the
    /// minibatch's KL exceeds 2 x `desired_kl`, multiply it by 1.5 below half of it, within
    /// 1% of `learning_rate` and `learning_rate`.
    AdaptiveKl,
}

/// The base-policy learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    #[default]
    Ppo,
    Sac,
}

/// SAC (FACTS section 5, ManiSkill's baseline): twin critics with Polyak targets,
/// auto-tuned temperature, tanh-squashed Gaussian, a replay buffer on the device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Env steps per env per iteration (one fused collect + update call).
    pub steps_per_iteration: u32,
    /// Replay capacity in transitions (all envs together).
    pub buffer_size: u64,
    pub batch_size: u32,
    pub gamma: f64,
    pub tau: f64,
    pub learning_rate: f64,
    /// Transitions collected with uniform random actions before the first update.
    pub learning_starts: u64,
    /// Gradient updates per collected transition.
    pub utd_ratio: f64,
    pub hidden_sizes: Vec<u32>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            steps_per_iteration: 4,
            buffer_size: 1_000_000,
            batch_size: 1024,
            gamma: 0.8,
            tau: 0.01,
            learning_rate: 3e-4,
            learning_starts: 4000,
            utd_ratio: 0.5,
            hidden_sizes: vec![256, 256, 256],
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many iterations (0: only after the last).
    pub every: u32,
    /// Evaluation envs, one deterministic episode each.
    pub num_envs: u32,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self { every: 10, num_envs: 512 }
    }
}

/// Domain randomisation (report Algorithm 1, Table 1): every range ramps from its
/// default (1 for scale, density, friction; 0 for force and noise) to its full
/// width between `start_step` and `end_step` global env steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizationConfig {
    pub enabled: bool,
    pub start_step: u64,
    pub end_step: u64,
    /// Object scale [low, high].
    pub scale: [f64; 2],
    /// Object density factor [low, high] (1 = the object's real mass).
    pub density: [f64; 2],
    /// Friction coefficient of the object's contacts [low, high].
    pub friction: [f64; 2],
    /// Largest external push on a grasped object, N per kg of object mass.
    pub disturbance_force: f64,
    /// Per-step decay of the previous push.
    pub disturbance_decay: f64,
    /// Per-step probability of a new push.
    pub disturbance_probability: f64,
    /// Per-episode uniform noise on observed joint positions (rad).
    pub joint_noise: f64,
    /// Per-episode uniform noise on the observed object position (m).
    pub object_noise: f64,
}

impl Default for RandomizationConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            start_step: 0,
            end_step: 10_000_000,
            scale: [0.7, 1.2],
            density: [0.5, 5.0],
            friction: [0.5, 1.1],
            disturbance_force: 2.0,
            disturbance_decay: 0.8,
            disturbance_probability: 0.1,
            joint_noise: 0.005,
            object_noise: 0.005,
        }
    }
}

impl PipelineConfig {
    /// Env steps one training iteration collects.
    pub fn steps_per_iteration(&self) -> u64 {
        let per_env = match self.train.algorithm {
            Algorithm::Ppo => self.ppo.rollout_steps,
            Algorithm::Sac => self.sac.steps_per_iteration,
        };
        u64::from(self.task.num_envs) * u64::from(per_env)
    }

    /// Iterations needed to cover `train.total_env_steps`.
    pub fn num_iterations(&self) -> u64 {
        self.train.total_env_steps.div_ceil(self.steps_per_iteration()).max(1)
    }

    /// This config with the `ppo`, `sac`, `adaptation` and `finetune` learning rates times `factor`
    /// (a rollback after non-finite losses).
    pub fn with_learning_rates_scaled(&self, factor: f64) -> Self {
        let mut cfg = self.clone();
        cfg.ppo.learning_rate *= factor;
        cfg.sac.learning_rate *= factor;
        cfg.adaptation.learning_rate *= factor;
        cfg.finetune.learning_rate *= factor;
        cfg
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a validated config always serialises")
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a validated config always serialises")
    }

    /// Range and consistency checks that serde's types cannot express.
    pub fn validate(&self, file: &Path) -> Result<(), ConfigError> {
        let range = |key: &str, value: String, allowed: &str| ConfigError::Range {
            file: file.to_path_buf(),
            key: key.into(),
            value,
            allowed: allowed.into(),
        };
        macro_rules! check {
            ($key:literal, $v:expr, $ok:expr, $allowed:literal) => {
                let v = $v;
                #[allow(clippy::redundant_closure_call)]
                if !($ok)(v) {
                    return Err(range($key, format!("{v}"), $allowed));
                }
            };
        }
        check!(
            "run.name",
            &self.run.name,
            |n: &String| valid_name(n),
            "1-64 characters of letters, digits, '-', '_', '.'"
        );
        check!("task.name", &self.task.name, |n: &String| !n.is_empty(), "a task from `bigrasp-pipeline tasks`");
        check!("task.num_envs", self.task.num_envs, |v| (1..=262_144).contains(&v), "1 to 262144");
        if let Some(len) = self.task.episode_length {
            check!("task.episode_length", len, |v| (1..=10_000).contains(&v), "1 to 10000");
        }
        check!("task.depth_size", self.task.depth_size, |v| (4..=256).contains(&v), "4 to 256");
        check!("task.history_length", self.task.history_length, |v| v <= 1000, "0 to 1000");
        // A reward switch that only some tasks' rewards have: off its default only on those.
        let task_switch = |key: &str, value: bool, default: bool, tasks: &[&str], what: &str| {
            if value == default || tasks.contains(&self.task.name.as_str()) {
                return Ok(());
            }
            Err(range(key, value.to_string(), &format!("{default} ({what} {} only)", tasks.join(" and "))))
        };
        task_switch(
            "task.approach_reward",
            self.task.approach_reward,
            default_approach_reward(),
            &APPROACH_REWARD_TASKS,
            "it switches the approach stage of",
        )?;
        task_switch(
            "task.grasp_shaping",
            self.task.grasp_shaping,
            false,
            &GRASP_SHAPING_TASKS,
            "the grasp shaping exists in",
        )?;
        task_switch(
            "task.tcp_orientation_obs",
            self.task.tcp_orientation_obs,
            false,
            &TCP_ORIENTATION_TASKS,
            "the optional hand orientations exist in",
        )?;
        task_switch(
            "task.maniskill_arm_gains",
            self.task.maniskill_arm_gains,
            false,
            &MANISKILL_ARM_GAINS_TASKS,
            "ManiSkill's arm PD exists in",
        )?;
        if self.task.grasp_check != GraspCheck::default() && !GRASP_CHECK_TASKS.contains(&self.task.name.as_str()) {
            let allowed = format!(
                "\"{}\" (the other grasp flag exists in {} only)",
                GraspCheck::default(),
                GRASP_CHECK_TASKS.join(" and ")
            );
            return Err(range("task.grasp_check", format!("\"{}\"", self.task.grasp_check), &allowed));
        }
        // A training-start curriculum: a share in [0, 1], above 0 only for some tasks' PPO.
        let start_curriculum = |key: &str, value: f64, tasks: &[&str]| {
            if !(0.0..=1.0).contains(&value) {
                return Err(range(key, value.to_string(), "0 to 1"));
            }
            if value > 0.0 && (!tasks.contains(&self.task.name.as_str()) || self.train.algorithm != Algorithm::Ppo) {
                let allowed =
                    format!("0 (a start curriculum of {} with train.algorithm = \"ppo\" only)", tasks.join(" and "));
                return Err(range(key, value.to_string(), &allowed));
            }
            Ok(())
        };
        start_curriculum("task.pushed_start_fraction", self.task.pushed_start_fraction, &PUSHED_START_TASKS)?;
        start_curriculum("task.pregrasp_start_fraction", self.task.pregrasp_start_fraction, &PREGRASP_START_TASKS)?;
        start_curriculum("task.held_start_fraction", self.task.held_start_fraction, &HELD_START_TASKS)?;
        start_curriculum("task.reach_start_fraction", self.task.reach_start_fraction, &PREGRASP_START_TASKS)?;
        let [low, high] = self.task.pushed_start_y;
        let shown = format!("[{low}, {high}]");
        if !(0.0 <= low && low < high && high <= 0.2) {
            return Err(range("task.pushed_start_y", shown, "[low, high] with 0 <= low < high <= 0.2"));
        }
        if self.task.pushed_start_y != DEFAULT_PUSHED_START_Y
            && !PREGRASP_START_TASKS.contains(&self.task.name.as_str())
        {
            let [default_low, default_high] = DEFAULT_PUSHED_START_Y;
            let allowed = format!("[{default_low}, {default_high}] (other ranges for two_robot_pick_cube only)");
            return Err(range("task.pushed_start_y", shown, &allowed));
        }
        let p = &self.ppo;
        check!("ppo.rollout_steps", p.rollout_steps, |v| (1..=10_000).contains(&v), "1 to 10000");
        check!("ppo.gamma", p.gamma, |v| (0.0..=1.0).contains(&v), "0 to 1");
        check!("ppo.gae_lambda", p.gae_lambda, |v| (0.0..=1.0).contains(&v), "0 to 1");
        check!("ppo.clip_coef", p.clip_coef, |v: f64| v > 0.0 && v < 1.0, "greater than 0, less than 1");
        check!("ppo.learning_rate", p.learning_rate, |v: f64| v > 0.0 && v <= 1.0, "greater than 0, at most 1");
        check!("ppo.adam_eps", p.adam_eps, |v: f64| v > 0.0 && v < 1.0, "greater than 0, less than 1");
        check!("ppo.update_epochs", p.update_epochs, |v| (1..=100).contains(&v), "1 to 100");
        check!("ppo.num_minibatches", p.num_minibatches, |v| (1..=4096).contains(&v), "1 to 4096");
        check!("ppo.ent_coef", p.ent_coef, |v: f64| (0.0..=1.0).contains(&v), "0 to 1");
        check!("ppo.action_bound_coef", p.action_bound_coef, |v: f64| (0.0..=100.0).contains(&v), "0 to 100");
        check!("ppo.vf_coef", p.vf_coef, |v: f64| v > 0.0 && v <= 10.0, "greater than 0, at most 10");
        check!("ppo.max_grad_norm", p.max_grad_norm, |v: f64| v > 0.0, "greater than 0");
        check!("ppo.target_kl", p.target_kl, |v: f64| v > 0.0, "greater than 0 (use a large value to disable)");
        check!("ppo.desired_kl", p.desired_kl, |v: f64| v > 0.0 && v < 1.0, "greater than 0, less than 1");
        if p.lr_schedule == LrSchedule::AdaptiveKl && p.desired_kl * 2.0 >= p.target_kl {
            return Err(range(
                "ppo.desired_kl",
                format!("{}", p.desired_kl),
                "less than half of ppo.target_kl with lr_schedule = \"adaptive_kl\" (else the early stop cuts updates before the rate adapts)",
            ));
        }
        check!("ppo.hidden_sizes", p.hidden_sizes.len(), |n| (1..=8).contains(&n), "1 to 8 layers");
        if let Some(w) = p.hidden_sizes.iter().find(|w| !(1..=4096).contains(*w)) {
            return Err(range("ppo.hidden_sizes", w.to_string(), "layer widths of 1 to 4096"));
        }
        check!("ppo.init_log_std", p.init_log_std, |v: f64| (-5.0..=2.0).contains(&v), "-5 to 2");
        if let Some(v) = p.gripper_init_log_std {
            check!("ppo.gripper_init_log_std", v, |v: f64| (-5.0..=2.0).contains(&v), "-5 to 2");
        }
        check!("ppo.reward_scale", p.reward_scale, |v: f64| v > 0.0 && v.is_finite(), "greater than 0");
        check!("train.total_env_steps", self.train.total_env_steps, |v| v >= 1, "at least 1");
        check!("train.checkpoint_every", self.train.checkpoint_every, |v| v >= 1, "at least 1");
        check!(
            "train.checkpoint_min_interval_s",
            self.train.checkpoint_min_interval_s,
            |v: f64| (0.0..=86_400.0).contains(&v),
            "0 to 86400"
        );
        check!(
            "train.rollback_lr_factor",
            self.train.rollback_lr_factor,
            |v: f64| v > 0.0 && v < 1.0,
            "greater than 0, less than 1"
        );
        check!("eval.num_envs", self.eval.num_envs, |v| (1..=65_536).contains(&v), "1 to 65536");
        let r = &self.randomization;
        if r.end_step <= r.start_step {
            return Err(range(
                "randomization.end_step",
                r.end_step.to_string(),
                "greater than randomization.start_step",
            ));
        }
        for (key, [lo, hi]) in [
            ("randomization.scale", r.scale),
            ("randomization.density", r.density),
            ("randomization.friction", r.friction),
        ] {
            if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
                return Err(range(key, format!("[{lo}, {hi}]"), "[low, high] with 0 < low <= high"));
            }
        }
        check!("randomization.disturbance_force", r.disturbance_force, |v: f64| (0.0..=100.0).contains(&v), "0 to 100");
        check!("randomization.disturbance_decay", r.disturbance_decay, |v: f64| (0.0..=1.0).contains(&v), "0 to 1");
        check!(
            "randomization.disturbance_probability",
            r.disturbance_probability,
            |v: f64| (0.0..=1.0).contains(&v),
            "0 to 1"
        );
        check!("randomization.joint_noise", r.joint_noise, |v: f64| (0.0..=1.0).contains(&v), "0 to 1");
        check!("randomization.object_noise", r.object_noise, |v: f64| (0.0..=1.0).contains(&v), "0 to 1");
        check!("encoder.latent_size", self.encoder.latent_size, |v| (1..=1024).contains(&v), "1 to 1024");
        let q = &self.sac;
        check!("sac.steps_per_iteration", q.steps_per_iteration, |v| (1..=10_000).contains(&v), "1 to 10000");
        check!("sac.buffer_size", q.buffer_size, |v| (1..=100_000_000).contains(&v), "1 to 100000000");
        check!("sac.batch_size", q.batch_size, |v| (1..=65_536).contains(&v), "1 to 65536");
        check!("sac.gamma", q.gamma, |v| (0.0..=1.0).contains(&v), "0 to 1");
        check!("sac.tau", q.tau, |v: f64| v > 0.0 && v <= 1.0, "greater than 0, at most 1");
        check!("sac.learning_rate", q.learning_rate, |v: f64| v > 0.0 && v <= 1.0, "greater than 0, at most 1");
        check!("sac.utd_ratio", q.utd_ratio, |v: f64| v > 0.0 && v <= 64.0, "greater than 0, at most 64");
        check!("sac.hidden_sizes", q.hidden_sizes.len(), |n| (1..=8).contains(&n), "1 to 8 layers");
        if q.learning_starts > q.buffer_size {
            return Err(range("sac.learning_starts", q.learning_starts.to_string(), "at most sac.buffer_size"));
        }
        let f = &self.preference;
        check!("preference.pretrain_env_steps", f.pretrain_env_steps, |v| v <= 1_000_000_000, "0 to 1000000000");
        check!("preference.knn_k", f.knn_k, |v| (1..=100).contains(&v), "1 to 100");
        check!("preference.query_every", f.query_every, |v| v >= 1, "at least 1");
        check!("preference.queries_per_round", f.queries_per_round, |v| (1..=100_000).contains(&v), "1 to 100000");
        check!("preference.segment_length", f.segment_length, |v| (1..=1000).contains(&v), "1 to 1000");
        check!("preference.ensemble_size", f.ensemble_size, |v| (1..=16).contains(&v), "1 to 16");
        check!(
            "preference.reward_hidden_sizes",
            f.reward_hidden_sizes.len(),
            |n| (1..=8).contains(&n),
            "1 to 8 layers"
        );
        check!("preference.reward_batch_size", f.reward_batch_size, |v| (1..=65_536).contains(&v), "1 to 65536");
        check!(
            "preference.reward_learning_rate",
            f.reward_learning_rate,
            |v: f64| v > 0.0 && v <= 1.0,
            "greater than 0, at most 1"
        );
        check!("preference.reward_epochs", f.reward_epochs, |v| (1..=10_000).contains(&v), "1 to 10000");
        check!(
            "preference.reward_stop_accuracy",
            f.reward_stop_accuracy,
            |v: f64| (0.5..=1.0).contains(&v),
            "0.5 to 1 (1: no early stop)"
        );
        check!("preference.capacity", f.capacity, |v| (1..=10_000_000).contains(&v), "1 to 10000000");
        if let Err(e) = self.scripted_teacher.validate() {
            let (value, allowed) = match &e {
                TeacherConfigError::Range { value, allowed, .. } => (value.clone(), (*allowed).to_string()),
                TeacherConfigError::UnknownPreset { name } => (format!("\"{name}\""), Preset::NAMES.join(", ")),
            };
            return Err(range(&format!("scripted_teacher.{}", e.key()), value, &allowed));
        }
        check!("preference.image_size", f.image_size, |v| (16..=2048).contains(&v), "16 to 2048");
        if let Err(e) = self.vlm_teacher.validate() {
            let (value, allowed) = match &e {
                VlmConfigError::Range { value, allowed, .. } => (value.clone(), (*allowed).to_string()),
                VlmConfigError::Prompt { message, .. } => {
                    (self.vlm_teacher.prompt_file.display().to_string(), message.clone())
                }
            };
            return Err(range(&format!("vlm_teacher.{}", e.key()), value, &allowed));
        }
        if f.enabled {
            if self.train.algorithm != Algorithm::Sac {
                return Err(range(
                    "preference.enabled",
                    "true".into(),
                    "true only with train.algorithm = \"sac\" (Bi-GRASP learns its reward off-policy)",
                ));
            }
            if f.capacity < f.reward_batch_size {
                return Err(range(
                    "preference.capacity",
                    f.capacity.to_string(),
                    "at least preference.reward_batch_size",
                ));
            }
            let episode = self.task.episode_length.unwrap_or(u32::MAX);
            if f.segment_length > episode {
                return Err(range(
                    "preference.segment_length",
                    f.segment_length.to_string(),
                    "at most task.episode_length",
                ));
            }
        }
        let a = &self.adaptation;
        check!("adaptation.total_env_steps", a.total_env_steps, |v| v >= 1, "at least 1");
        check!("adaptation.rollout_steps", a.rollout_steps, |v| (1..=10_000).contains(&v), "1 to 10000");
        check!("adaptation.learning_rate", a.learning_rate, |v: f64| v > 0.0 && v <= 1.0, "greater than 0, at most 1");
        check!("adaptation.num_minibatches", a.num_minibatches, |v| (1..=4096).contains(&v), "1 to 4096");
        check!("adaptation.update_epochs", a.update_epochs, |v| (1..=100).contains(&v), "1 to 100");
        check!("adaptation.refresh_every", a.refresh_every, |v| v >= 1, "at least 1");
        if a.enabled {
            // The adapter predicts the encoder's z: without an encoder there is nothing to adapt to.
            if !self.encoder.enabled {
                return Err(range(
                    "adaptation.enabled",
                    "true".into(),
                    "true only with encoder.enabled = true (the adapter learns the encoder's z)",
                ));
            }
            // The proprioception CNN's convolutions (kernels 9, 7, 5, 3; strides 2, 2, 1, 1) need 45+ steps.
            if self.task.history_length < 45 {
                return Err(range(
                    "task.history_length",
                    self.task.history_length.to_string(),
                    "at least 45 when adaptation.enabled = true (the report uses 50)",
                ));
            }
            let batch = u64::from(self.task.num_envs) * u64::from(a.rollout_steps);
            if batch % u64::from(a.num_minibatches) != 0 {
                return Err(range(
                    "adaptation.num_minibatches",
                    a.num_minibatches.to_string(),
                    &format!("a divisor of task.num_envs x adaptation.rollout_steps = {batch}"),
                ));
            }
        }
        let t = &self.finetune;
        check!("finetune.total_env_steps", t.total_env_steps, |v| v >= 1, "at least 1");
        check!("finetune.learning_rate", t.learning_rate, |v: f64| v > 0.0 && v <= 1.0, "greater than 0, at most 1");
        check!("finetune.refresh_every", t.refresh_every, |v| v >= 1, "at least 1");
        if t.enabled && !a.enabled {
            return Err(range(
                "finetune.enabled",
                "true".into(),
                "true only with adaptation.enabled = true (the policy is fine-tuned on the adapter's z_hat)",
            ));
        }
        if t.enabled && self.train.algorithm != Algorithm::Ppo {
            return Err(range(
                "finetune.enabled",
                "true".into(),
                "true only with train.algorithm = \"ppo\" (the fine-tuning phase is PPO on the base policy)",
            ));
        }
        let batch = self.steps_per_iteration();
        if self.train.algorithm == Algorithm::Ppo && !batch.is_multiple_of(u64::from(p.num_minibatches)) {
            return Err(ConfigError::Inconsistent {
                file: file.to_path_buf(),
                message: format!(
                    "`task.num_envs` * `ppo.rollout_steps` = {batch} must be divisible by `ppo.num_minibatches` = {}; \
                     change one of the three",
                    p.num_minibatches
                ),
            });
        }
        Ok(())
    }
}

fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && !name.starts_with('.')
}

/// Load a config file, apply `--set key=value` overrides, deserialize and validate.
pub fn load(path: &Path, overrides: &[String]) -> Result<PipelineConfig, ConfigError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| ConfigError::Read { file: path.to_path_buf(), source })?;
    parse(&text, path, overrides)
}

/// Parse config text (named `file` in errors), apply overrides, validate.
pub fn parse(text: &str, file: &Path, overrides: &[String]) -> Result<PipelineConfig, ConfigError> {
    let mut table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Syntax { file: file.to_path_buf(), message: e.to_string() })?;
    for arg in overrides {
        apply_override(&mut table, arg)?;
    }
    let config: PipelineConfig = serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
        let key = e.path().to_string();
        ConfigError::Schema {
            file: file.to_path_buf(),
            key: if key == "." { "(top level)".into() } else { key },
            message: e.into_inner().to_string(),
        }
    })?;
    config.validate(file)?;
    Ok(config)
}

/// Apply one `dotted.key=value` override; the value is TOML (`3e-4`, `true`,
/// `[64, 64]`, `"text"`), and bare words are taken as strings.
pub fn apply_override(table: &mut toml::Table, arg: &str) -> Result<(), ConfigError> {
    let err = |message: String| ConfigError::Override { arg: arg.to_string(), message };
    let (key, raw) =
        arg.split_once('=').ok_or_else(|| err("expected KEY=VALUE, e.g. ppo.learning_rate=1e-4".into()))?;
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if key.is_empty() || parts.iter().any(|p| p.is_empty() || !p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
    {
        return Err(err("the key must be dotted names of letters, digits and '_', e.g. task.num_envs".into()));
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").ok_or_else(|| err("empty value".into()))?,
        Err(_) if !raw.is_empty() && !raw.contains(['"', '\'', '[', ']', '{', '}', '\n']) => {
            toml::Value::String(raw.into())
        }
        Err(e) => return Err(err(format!("value is not valid TOML: {}", e.message()))),
    };
    let (last, parents) = parts.split_last().expect("split of a non-empty key has a last part");
    let mut node = table;
    for (i, part) in parents.iter().enumerate() {
        let entry = node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = entry.as_table_mut().ok_or_else(|| err(format!("`{}` is not a table", parts[..=i].join("."))))?;
    }
    node.insert(last.to_string(), value);
    Ok(())
}

/// The default config for a task, as `run` resolves it (used by `bench`).
pub fn default_for_task(task: &str) -> PipelineConfig {
    PipelineConfig {
        run: RunConfig::default(),
        task: TaskConfig {
            name: task.into(),
            num_envs: default_num_envs(),
            episode_length: None,
            depth_cameras: false,
            depth_size: default_depth_size(),
            history_length: 0,
            approach_reward: default_approach_reward(),
            grasp_shaping: false,
            tcp_orientation_obs: false,
            maniskill_arm_gains: false,
            grasp_check: GraspCheck::default(),
            pushed_start_fraction: 0.0,
            pregrasp_start_fraction: 0.0,
            held_start_fraction: 0.0,
            reach_start_fraction: 0.0,
            pushed_start_y: DEFAULT_PUSHED_START_Y,
        },
        ppo: PpoConfig::default(),
        train: TrainConfig::default(),
        eval: EvalConfig::default(),
        randomization: RandomizationConfig::default(),
        encoder: EncoderConfig::default(),
        adaptation: AdaptationConfig::default(),
        finetune: FinetuneConfig::default(),
        sac: SacConfig::default(),
        preference: PreferenceConfig::default(),
        scripted_teacher: ScriptedTeacherConfig::default(),
        vlm_teacher: VlmTeacherConfig::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_str(text: &str, overrides: &[&str]) -> Result<PipelineConfig, ConfigError> {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        parse(text, Path::new("pipelines/test.toml"), &overrides)
    }

    const MINIMAL: &str = "[task]\nname = \"two_robot_pick_cube\"\n";

    #[test]
    fn minimal_config_gets_documented_defaults() {
        let cfg = parse_str(MINIMAL, &[]).unwrap();
        assert_eq!(cfg.task.num_envs, 2048);
        assert_eq!(cfg.ppo, PpoConfig::default());
        assert_eq!(cfg.ppo.gamma, 0.8);
        assert_eq!(cfg.eval.num_envs, 512);
        assert_eq!(cfg.num_iterations(), 20_000_000u64.div_ceil(2048 * 50));
    }

    #[test]
    fn unknown_key_names_key_and_allowed_fields() {
        let err = parse_str(&format!("{MINIMAL}[ppo]\nlearning_rat = 1e-3\n"), &[]).unwrap_err().to_string();
        assert!(err.contains("pipelines/test.toml"), "{err}");
        assert!(err.contains("learning_rat"), "{err}");
        assert!(err.contains("learning_rate"), "allowed keys listed: {err}");
    }

    #[test]
    fn wrong_type_names_key() {
        let err = parse_str(&format!("{MINIMAL}[ppo]\nupdate_epochs = \"four\"\n"), &[]).unwrap_err().to_string();
        assert!(err.contains("key `ppo.update_epochs`"), "{err}");
        assert!(err.contains("invalid type"), "{err}");
    }

    #[test]
    fn out_of_range_names_key_value_and_range() {
        let err = parse_str(&format!("{MINIMAL}[ppo]\ngamma = 1.5\n"), &[]).unwrap_err().to_string();
        assert_eq!(err, "pipelines/test.toml: key `ppo.gamma` = 1.5 is out of range; allowed: 0 to 1");
    }

    #[test]
    fn missing_task_section_is_reported() {
        let err = parse_str("[run]\nseed = 1\n", &[]).unwrap_err().to_string();
        assert!(err.contains("missing field `task`"), "{err}");
    }

    #[test]
    fn bad_platform_lists_variants() {
        let err = parse_str(&format!("{MINIMAL}[run]\nplatform = \"tpu\"\n"), &[]).unwrap_err().to_string();
        assert!(err.contains("run.platform") && err.contains("`cpu`") && err.contains("`gpu`"), "{err}");
    }

    #[test]
    fn overrides_are_typed_and_validated() {
        let cfg = parse_str(
            MINIMAL,
            &["ppo.learning_rate=1e-4", "task.num_envs=64", "run.name=abc", "ppo.hidden_sizes=[32, 32]"],
        )
        .unwrap();
        assert_eq!(cfg.ppo.learning_rate, 1e-4);
        assert_eq!(cfg.task.num_envs, 64);
        assert_eq!(cfg.run.name, "abc");
        assert_eq!(cfg.ppo.hidden_sizes, vec![32, 32]);
        let err = parse_str(MINIMAL, &["ppo.gamma=2"]).unwrap_err().to_string();
        assert!(err.contains("`ppo.gamma` = 2"), "{err}");
        let err = parse_str(MINIMAL, &["ppo.nope=2"]).unwrap_err().to_string();
        assert!(err.contains("nope"), "{err}");
        let err = parse_str(MINIMAL, &["gamma"]).unwrap_err().to_string();
        assert!(err.contains("expected KEY=VALUE"), "{err}");
        let err = parse_str(MINIMAL, &["task.name.x=1"]).unwrap_err().to_string();
        assert!(err.contains("`task.name` is not a table"), "{err}");
    }

    #[test]
    fn gripper_log_std_is_optional_and_checked() {
        let cfg = parse_str(MINIMAL, &[]).unwrap();
        assert_eq!(cfg.ppo.gripper_init_log_std, None);
        assert!(!cfg.to_toml().contains("gripper_init_log_std"), "an unset value is left out of the resolved config");
        let cfg = parse_str(MINIMAL, &["ppo.gripper_init_log_std=0.0"]).unwrap();
        assert_eq!(cfg.ppo.gripper_init_log_std, Some(0.0));
        assert_eq!(parse_str(&cfg.to_toml(), &[]).unwrap(), cfg);
        let err = parse_str(MINIMAL, &["ppo.gripper_init_log_std=3"]).unwrap_err().to_string();
        assert!(err.contains("`ppo.gripper_init_log_std` = 3") && err.contains("-5 to 2"), "{err}");
    }

    #[test]
    fn lr_schedule_is_an_enum_and_desired_kl_is_checked_against_the_early_stop() {
        assert_eq!(parse_str(MINIMAL, &[]).unwrap().ppo.lr_schedule, LrSchedule::Fixed);
        let cfg = parse_str(MINIMAL, &["ppo.lr_schedule=\"adaptive_kl\"", "ppo.desired_kl=0.02"]).unwrap();
        assert_eq!((cfg.ppo.lr_schedule, cfg.ppo.desired_kl), (LrSchedule::AdaptiveKl, 0.02));
        assert!(cfg.to_toml().contains("lr_schedule = \"adaptive_kl\""), "{}", cfg.to_toml());
        assert_eq!(parse_str(&cfg.to_toml(), &[]).unwrap(), cfg);
        let err = parse_str(MINIMAL, &["ppo.lr_schedule=\"cosine\""]).unwrap_err().to_string();
        assert!(err.contains("ppo.lr_schedule") && err.contains("`fixed`") && err.contains("`adaptive_kl`"), "{err}");
        let err = parse_str(MINIMAL, &["ppo.desired_kl=0"]).unwrap_err().to_string();
        assert!(err.contains("`ppo.desired_kl` = 0") && err.contains("greater than 0"), "{err}");
        // With the fixed rate desired_kl is unused, so only the adaptive schedule checks it
        // against the early stop.
        parse_str(MINIMAL, &["ppo.desired_kl=0.08"]).unwrap();
        let err =
            parse_str(MINIMAL, &["ppo.lr_schedule=\"adaptive_kl\"", "ppo.desired_kl=0.08"]).unwrap_err().to_string();
        assert!(err.contains("`ppo.desired_kl` = 0.08") && err.contains("half of ppo.target_kl"), "{err}");
    }

    #[test]
    fn finite_horizon_gae_is_an_opt_in_bool() {
        assert!(!parse_str(MINIMAL, &[]).unwrap().ppo.finite_horizon_gae);
        let cfg = parse_str(MINIMAL, &["ppo.finite_horizon_gae=true"]).unwrap();
        assert!(cfg.ppo.finite_horizon_gae);
        assert_eq!(parse_str(&cfg.to_toml(), &[]).unwrap(), cfg);
        let err = parse_str(MINIMAL, &["ppo.finite_horizon_gae=1"]).unwrap_err().to_string();
        assert!(err.contains("`ppo.finite_horizon_gae`") && err.contains("expected a boolean"), "{err}");
    }

    #[test]
    fn minibatch_divisibility_is_checked() {
        let err = parse_str(MINIMAL, &["task.num_envs=3", "ppo.rollout_steps=5"]).unwrap_err().to_string();
        assert!(err.contains("ppo.num_minibatches"), "{err}");
    }

    #[test]
    fn every_shipped_pipeline_is_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 9, "found {n} pipelines in {}", dir.display());
    }

    #[test]
    fn finetune_needs_an_adapter_and_ppo() {
        let rma = ["encoder.enabled=true", "task.history_length=50", "adaptation.enabled=true"];
        let with = |extra: &[&'static str]| -> Vec<&'static str> { [&rma[..], extra].concat() };
        let cfg = parse_str(MINIMAL, &with(&["finetune.enabled=true", "finetune.total_env_steps=640"])).unwrap();
        assert!(cfg.finetune.enabled && cfg.finetune.total_env_steps == 640);
        assert_eq!(cfg.finetune.learning_rate, 1e-4);
        let err = parse_str(MINIMAL, &["finetune.enabled=true"]).unwrap_err().to_string();
        assert!(err.contains("key `finetune.enabled` = true") && err.contains("adaptation.enabled = true"), "{err}");
        let err =
            parse_str(MINIMAL, &with(&["finetune.enabled=true", "train.algorithm=\"sac\""])).unwrap_err().to_string();
        assert!(err.contains("key `finetune.enabled` = true") && err.contains("train.algorithm = \"ppo\""), "{err}");
        let err = parse_str(MINIMAL, &["finetune.learning_rate=0"]).unwrap_err().to_string();
        assert!(err.contains("key `finetune.learning_rate` = 0"), "{err}");
        assert_eq!(cfg.finetune.refresh_every, 1, "z_hat every step unless told");
        let err = parse_str(MINIMAL, &["finetune.refresh_every=0"]).unwrap_err().to_string();
        assert!(err.contains("key `finetune.refresh_every` = 0") && err.contains("at least 1"), "{err}");
        let err = parse_str(MINIMAL, &["finetune.steps=3"]).unwrap_err().to_string();
        assert!(err.contains("steps"), "{err}");
        // A rollback scales the fine-tuning learning rate with the others.
        assert_eq!(cfg.with_learning_rates_scaled(0.5).finetune.learning_rate, 5e-5);
    }

    #[test]
    fn sac_iterations_and_inconsistent_combinations() {
        let cfg =
            parse_str(MINIMAL, &["train.algorithm=\"sac\"", "task.num_envs=8", "sac.steps_per_iteration=5"]).unwrap();
        assert_eq!(cfg.steps_per_iteration(), 40);
        // bi-RMA SAC: the encoder with SAC is a valid combination.
        parse_str(MINIMAL, &["train.algorithm=\"sac\"", "encoder.enabled=true"]).unwrap();
        let err = parse_str(MINIMAL, &["sac.buffer_size=100", "sac.learning_starts=200"]).unwrap_err().to_string();
        assert!(err.contains("key `sac.learning_starts` = 200"), "{err}");
        let err = parse_str(MINIMAL, &["train.algorithm=\"ddpg\""]).unwrap_err().to_string();
        assert!(err.contains("ddpg") && err.contains("ppo") && err.contains("sac"), "{err}");
        let err = parse_str(MINIMAL, &["adaptation.enabled=true"]).unwrap_err().to_string();
        assert!(err.contains("key `adaptation.enabled` = true"), "{err}");
        // The approach stage exists in the lift tasks' rewards only.
        let err = parse_str(MINIMAL, &["task.approach_reward=false"]).unwrap_err().to_string();
        assert!(err.contains("key `task.approach_reward` = false") && err.contains("two_robot_lift_ycb"), "{err}");
        let cfg = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", "task.approach_reward=false"]).unwrap();
        assert!(!cfg.task.approach_reward);
        // The grasp shaping exists in Pick Cube's reward only.
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", "task.grasp_shaping=true"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("key `task.grasp_shaping` = true") && err.contains("two_robot_pick_cube"), "{err}");
        let cfg = parse_str(MINIMAL, &["task.grasp_shaping=true"]).unwrap();
        assert!(cfg.task.grasp_shaping);
        // The optional hand orientations: Pick Cube only (Pick YCB observes them always).
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_pick_ycb\"", "task.tcp_orientation_obs=true"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("key `task.tcp_orientation_obs` = true") && err.contains("two_robot_pick_cube"), "{err}");
        assert!(parse_str(MINIMAL, &["task.tcp_orientation_obs=true"]).unwrap().task.tcp_orientation_obs);
        // ManiSkill's arm gains: the gripper tasks, not Push Box's sticks.
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_push_box\"", "task.maniskill_arm_gains=true"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("key `task.maniskill_arm_gains` = true") && err.contains("two_robot_lift_ycb"), "{err}");
        assert!(parse_str(MINIMAL, &["task.maniskill_arm_gains=true"]).unwrap().task.maniskill_arm_gains);
        let lift = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", "task.maniskill_arm_gains=true"]);
        assert!(lift.unwrap().task.maniskill_arm_gains);
        let err = parse_str(MINIMAL, &["task.maniskill_arm_gains=1"]).unwrap_err().to_string();
        assert!(err.contains("maniskill_arm_gains"), "{err}");
    }

    #[test]
    fn grasp_check_defaults_to_the_force_check_and_the_old_flag_only_for_the_handover_tasks() {
        assert_eq!(parse_str(MINIMAL, &[]).unwrap().task.grasp_check, GraspCheck::ForceDirection);
        let old = parse_str(MINIMAL, &["task.grasp_check=\"pads_touching\""]).unwrap();
        assert_eq!(old.task.grasp_check, GraspCheck::PadsTouching);
        let ycb = parse_str(MINIMAL, &["task.name=\"two_robot_pick_ycb\"", "task.grasp_check=\"pads_touching\""]);
        assert_eq!(ycb.unwrap().task.grasp_check, GraspCheck::PadsTouching);
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", "task.grasp_check=\"pads_touching\""])
            .unwrap_err()
            .to_string();
        assert!(err.contains("key `task.grasp_check`") && err.contains("two_robot_pick_ycb"), "{err}");
        let err = parse_str(MINIMAL, &["task.grasp_check=\"pads\""]).unwrap_err().to_string();
        assert!(err.contains("grasp_check") && err.contains("force_direction"), "{err}");
        // The pushed-start curriculum: a share, Pick Cube's PPO training only.
        let err = parse_str(MINIMAL, &["task.pushed_start_fraction=1.5"]).unwrap_err().to_string();
        assert!(err.contains("key `task.pushed_start_fraction` = 1.5") && err.contains("0 to 1"), "{err}");
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", "task.pushed_start_fraction=0.5"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("key `task.pushed_start_fraction` = 0.5") && err.contains("two_robot_pick_ycb"), "{err}");
        assert!(parse_str(MINIMAL, &["task.name=\"two_robot_pick_ycb\"", "task.pushed_start_fraction=0.5"]).is_ok());
        let err =
            parse_str(MINIMAL, &["train.algorithm=\"sac\"", "task.pushed_start_fraction=0.5"]).unwrap_err().to_string();
        assert!(err.contains("train.algorithm = \"ppo\""), "{err}");
        let cfg = parse_str(MINIMAL, &["task.pushed_start_fraction=0.5"]).unwrap();
        assert_eq!(cfg.task.pushed_start_fraction, 0.5);
        // The pre-grasp, held and reach starts: each a share, PPO training only; the held
        // starts on Pick Cube and Pick YCB, the other two on Pick Cube only.
        let keys = ["pregrasp_start_fraction", "held_start_fraction", "reach_start_fraction"];
        for key in keys {
            for bad in ["-0.1", "-1", "1.5"] {
                let err = parse_str(MINIMAL, &[&format!("task.{key}={bad}")]).unwrap_err().to_string();
                assert!(err.contains(&format!("key `task.{key}` = {bad}")) && err.contains("0 to 1"), "{err}");
            }
            let set = format!("task.{key}=0.25");
            let on_pick_ycb = parse_str(MINIMAL, &["task.name=\"two_robot_pick_ycb\"", &set]);
            if key == "held_start_fraction" {
                assert_eq!(on_pick_ycb.unwrap().task.held_start_fraction, 0.25);
                let err = parse_str(MINIMAL, &["task.name=\"two_robot_lift_ycb\"", &set]).unwrap_err().to_string();
                assert!(
                    err.contains("key `task.held_start_fraction` = 0.25")
                        && err.contains("two_robot_pick_cube and two_robot_pick_ycb"),
                    "{err}"
                );
            } else {
                let err = on_pick_ycb.unwrap_err().to_string();
                assert!(
                    err.contains(&format!("key `task.{key}` = 0.25")) && err.contains("two_robot_pick_cube"),
                    "{err}"
                );
            }
            let err = parse_str(MINIMAL, &["train.algorithm=\"sac\"", &set]).unwrap_err().to_string();
            assert!(
                err.contains(&format!("key `task.{key}` = 0.25")) && err.contains("train.algorithm = \"ppo\" only"),
                "{err}"
            );
            let task = parse_str(MINIMAL, &[&set]).unwrap().task;
            let read = [task.pregrasp_start_fraction, task.held_start_fraction, task.reach_start_fraction];
            let expected = keys.map(|k| if k == key { 0.25 } else { 0.0 });
            assert_eq!(read, expected, "{key}");
        }
        // The pushed-start box's y range: ordered, inside [0, 0.2], Pick Cube only.
        assert_eq!(parse_str(MINIMAL, &["task.pushed_start_y=[0.0, 0.15]"]).unwrap().task.pushed_start_y, [0.0, 0.15]);
        let err = parse_str(MINIMAL, &["task.pushed_start_y=[0.15, 0.05]"]).unwrap_err().to_string();
        assert!(
            err.contains("key `task.pushed_start_y` = [0.15, 0.05]") && err.contains("0 <= low < high <= 0.2"),
            "{err}"
        );
        let err = parse_str(MINIMAL, &["task.pushed_start_y=[-0.1, 0.15]"]).unwrap_err().to_string();
        assert!(err.contains("key `task.pushed_start_y` = [-0.1, 0.15]"), "{err}");
        let err = parse_str(MINIMAL, &["task.name=\"two_robot_pick_ycb\"", "task.pushed_start_y=[0.0, 0.15]"])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("key `task.pushed_start_y` = [0, 0.15]") && err.contains("two_robot_pick_cube only"),
            "{err}"
        );
    }

    #[test]
    fn randomization_ranges_are_checked() {
        let err = parse_str(MINIMAL, &["randomization.density=[2.0, 1.0]"]).unwrap_err().to_string();
        assert!(err.contains("key `randomization.density` = [2, 1]"), "{err}");
        let err =
            parse_str(MINIMAL, &["randomization.start_step=5", "randomization.end_step=5"]).unwrap_err().to_string();
        assert!(err.contains("randomization.end_step"), "{err}");
        let cfg = parse_str(MINIMAL, &["randomization.enabled=true", "randomization.scale=[0.8, 1.1]"]).unwrap();
        assert!(cfg.randomization.enabled);
        assert_eq!(cfg.randomization.scale, [0.8, 1.1]);
    }

    #[test]
    fn resolved_config_round_trips() {
        let cfg = parse_str(MINIMAL, &["task.episode_length=50"]).unwrap();
        let again = parse_str(&cfg.to_toml(), &[]).unwrap();
        assert_eq!(cfg, again);
    }

    #[test]
    fn docs_list_every_key_with_its_default() {
        let docs = include_str!("../../../docs/config.md");
        let value = toml::Value::try_from(default_for_task("two_robot_pick_cube")).unwrap();
        for (section, table) in value.as_table().unwrap() {
            for (key, default) in table.as_table().unwrap() {
                let dotted = format!("`{section}.{key}`");
                let line = docs
                    .lines()
                    .find(|l| l.contains(&dotted))
                    .unwrap_or_else(|| panic!("{dotted} missing from docs/config.md"));
                if section != "task" || key != "name" {
                    let shown = default.to_string().replace('"', "");
                    assert!(
                        line.contains(&shown),
                        "docs/config.md row for {dotted} should show default {shown}: {line}"
                    );
                }
            }
        }
    }
}
