"""PyTorch versions of the four network workloads of issue 3 (`chorus bench nn`), for a
side-by-side comparison on the same machine. Prints `NAME MEDIAN_MS` lines like the Rust side.

    /path/to/venv/bin/python tools/torch/bench_workloads.py [qmix ppo act4 act1000] [--reps 15]

Mirrors crates/chorus-nn/src/workloads.rs: two separate QMIX agents Linear(45->64)+ReLU ->
GRUCell(64) -> Linear(64->5) over 64 sequences of T=100 (T+1 observations), target networks,
double Q, hypernetwork mixer (state 90, embed 32, abs weights, ELU), summed squared TD error,
clip_grad_norm_(10), Adam, soft target update; PPO policy 27->64->64->5 and value 108->64->64->1
(tanh) on a minibatch of 25,000, clipped surrogate + clipped Huber value loss - 0.01 entropy,
clip 10, Adam; acting: one GRU agent step under no_grad for batch 4 and 1000.
"""
import sys, time, statistics
import torch
import torch.nn as nn
import torch.nn.functional as F

torch.manual_seed(0)
THREADS = int(next((a.split("=")[1] for a in sys.argv if a.startswith("--threads=")), "2"))
torch.set_num_threads(THREADS)


class Agent(nn.Module):
    def __init__(self, o=45, h=64, a=5):
        super().__init__()
        self.fc1 = nn.Linear(o, h)
        self.gru = nn.GRUCell(h, h)
        self.fc2 = nn.Linear(h, a)

    def seq(self, obs):  # obs [T+1, B, O]
        h = torch.zeros(obs.shape[1], self.gru.hidden_size)
        x = F.relu(self.fc1(obs))
        out = []
        for t in range(obs.shape[0]):
            h = self.gru(x[t], h)
            out.append(h)
        return self.fc2(torch.stack(out))

    def step(self, obs, h):
        h = self.gru(F.relu(self.fc1(obs)), h)
        return self.fc2(h), h


class Mixer(nn.Module):
    def __init__(self, n=2, s=90, e=32):
        super().__init__()
        self.n, self.e = n, e
        self.w1 = nn.Linear(s, n * e)
        self.b1 = nn.Linear(s, e)
        self.w2 = nn.Linear(s, e)
        self.b2 = nn.Sequential(nn.Linear(s, e), nn.ReLU(), nn.Linear(e, 1))

    def forward(self, q, s):  # q [R, N], s [R, S]
        w1 = torch.abs(self.w1(s)).view(-1, self.n, self.e)
        h = F.elu(torch.bmm(q.unsqueeze(1), w1) + self.b1(s).unsqueeze(1))
        w2 = torch.abs(self.w2(s)).view(-1, self.e, 1)
        return (torch.bmm(h, w2) + self.b2(s).unsqueeze(1)).view(-1)


def qmix_workload():
    n, T, B, O, A = 2, 100, 64, 45, 5
    agents = nn.ModuleList([Agent() for _ in range(n)])
    mixer = Mixer()
    t_agents = nn.ModuleList([Agent() for _ in range(n)])
    t_mixer = Mixer()
    t_agents.load_state_dict(agents.state_dict())
    t_mixer.load_state_dict(mixer.state_dict())
    params = list(agents.parameters()) + list(mixer.parameters())
    opt = torch.optim.Adam(params, lr=7e-4)
    obs = [torch.randn(T + 1, B, O) for _ in range(n)]
    state = torch.cat(obs, dim=-1)
    acts = [torch.randint(0, A, (T, B)) for _ in range(n)]
    rew = torch.randn(T, B)

    def step():
        qs, qn = [], []
        for i in range(n):
            q = agents[i].seq(obs[i])
            qs.append(q[:-1].gather(-1, acts[i].unsqueeze(-1)).squeeze(-1))
            with torch.no_grad():
                greedy = q[1:].argmax(-1, keepdim=True)
                qt = t_agents[i].seq(obs[i])
                qn.append(qt[1:].gather(-1, greedy).squeeze(-1))
        qtot = mixer(torch.stack(qs, -1).view(-1, n), state[:-1].reshape(-1, n * O))
        with torch.no_grad():
            qtot_t = t_mixer(torch.stack(qn, -1).view(-1, n), state[1:].reshape(-1, n * O))
            y = rew.view(-1) + 0.99 * qtot_t
        loss = ((qtot - y) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        with torch.no_grad():
            for tp, p in zip(list(t_agents.parameters()) + list(t_mixer.parameters()), params):
                tp.mul_(0.995).add_(p, alpha=0.005)
        return loss.item()

    return step


def ppo_workload():
    M = 25_000
    pol = nn.Sequential(nn.Linear(27, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 5))
    val = nn.Sequential(nn.Linear(108, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))
    params = list(pol.parameters()) + list(val.parameters())
    opt = torch.optim.Adam(params, lr=7e-4, eps=1e-5)
    obs, jobs = torch.randn(M, 27), torch.randn(M, 108)
    acts = torch.randint(0, 5, (M,))
    old_logp, adv = torch.randn(M) * 0.1 - 1.6, torch.randn(M)
    old_v, ret = torch.randn(M), torch.randn(M)

    def step():
        logits = pol(obs)
        logp_all = F.log_softmax(logits, -1)
        logp = logp_all.gather(-1, acts.unsqueeze(-1)).squeeze(-1)
        ratio = torch.exp(logp - old_logp)
        surr = torch.min(ratio * adv, torch.clamp(ratio, 0.8, 1.2) * adv)
        ent = -(logp_all.exp() * logp_all).sum(-1).mean()
        v = val(jobs).squeeze(-1)
        v_clip = old_v + (v - old_v).clamp(-0.2, 0.2)
        vl = torch.max(F.huber_loss(v, ret, reduction="none", delta=10.0),
                       F.huber_loss(v_clip, ret, reduction="none", delta=10.0)).mean()
        loss = -surr.mean() + vl - 0.01 * ent
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        return loss.item()

    return step


def act_workload(b):
    ag = Agent()
    obs, h = torch.randn(b, 45), torch.zeros(b, 64)

    def step():
        nonlocal h
        with torch.no_grad():
            q, h = ag.step(obs, h)
        return float(q[0, 0])

    return step


def main():
    args = sys.argv[1:]
    reps = 15
    if "--reps" in args:
        k = args.index("--reps")
        reps = max(7, int(args[k + 1]))
        del args[k : k + 2]
    names = [a for a in args if not a.startswith("--")] or ["qmix", "ppo", "act4", "act1000"]
    for name in names:
        f = {"qmix": qmix_workload, "ppo": ppo_workload,
             "act4": lambda: act_workload(4), "act1000": lambda: act_workload(1000)}[name]()
        inner = 200 if name.startswith("act") else 1
        for _ in range(3 * inner):
            f()
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            for _ in range(inner):
                f()
            times.append((time.perf_counter() - t0) / inner * 1e3)
        print(f"{name} {statistics.median(times):.4f}", flush=True)


if __name__ == "__main__":
    main()
