"""Where the Push Box adapter loses success: per-step z error and controllers with different z."""
import json, sys, tomllib, time
import jax, jax.numpy as jnp, numpy as np
from jax_kernels.api import AdaptTrainer
from jax_kernels.envs import batched_step

run = sys.argv[1]
cfg_json = json.dumps(tomllib.loads(open(f"{run}/config.toml").read()))
t = AdaptTrainer(cfg_json, f"{run}/checkpoints/best")
t.load_checkpoint(f"{run}/checkpoints/adapter_best")
env, actor, adapter = t.env, t.actor, t.adapter
s = t.state
beta = env.rand.beta(t.base_env_steps)
print("beta", beta, "episode", env.episode_length, "history", env.history_length)
v_step = batched_step(env)
N = 512

def rollout(mode, key, warm=0):
    keys = jax.random.split(key, N)
    st = jax.vmap(env.reset)(keys, jnp.full(N, beta, jnp.float32))
    z_mean_fixed = None
    def step(carry, tt):
        st, fin, once, atend = carry
        z = actor.apply(s.policy_params, st.privileged, method=actor.encode)
        zh = adapter.apply(s.adapter_vars, st.history)
        if mode == "true":
            use = z
        elif mode == "hat":
            use = zh
        elif mode == "mean":
            use = jnp.broadcast_to(z.mean(0), z.shape)
        elif mode == "hat_after_warm":
            use = jnp.where(tt < warm, z, zh)
        a = actor.apply(s.policy_params, st.obs, use, method=actor.deterministic_action)
        nx = v_step(st, a)
        first = nx.done & ~fin
        once = jnp.where(first, nx.success_once, once)
        atend = jnp.where(first, nx.success, atend)
        err = jnp.sum((zh - z) ** 2, -1)
        return (nx, fin | nx.done, once, atend), (err.mean(), jnp.sum(z.var(0)))
    z0 = jnp.zeros(N, bool)
    (_, _, once, atend), (err, zvar) = jax.lax.scan(step, (st, z0, z0, z0), jnp.arange(env.episode_length))
    return once.mean(), atend.mean(), err, zvar

f = jax.jit(rollout, static_argnums=(0, 2))
key = jax.random.PRNGKey(7)
for mode, warm in [("true", 0), ("hat", 0), ("mean", 0), ("hat_after_warm", 4), ("hat_after_warm", 8)]:
    t0 = time.time()
    once, atend, err, zvar = f(mode, key, warm)
    print(f"{mode:15s} warm={warm} once={float(once):.3f} at_end={float(atend):.3f}  ({time.time()-t0:.0f}s)")
    if mode == "hat":
        print("per-step z_hat MSE:", np.round(np.asarray(err), 3))
        print("per-step total z var:", np.round(np.asarray(zvar), 3))
