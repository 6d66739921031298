"""PyTorch side of `imitate bench learner`: the same Gaussian MLP (11-256-256-2, tanh,
learned log-std), batch 256, Adam, one thread. Prints `samples_per_second` and
`latency_us` (batch-1 inference, no autograd). Exits 1 when torch is not importable."""
import sys
import time

try:
    import torch
except ImportError:
    sys.exit(1)

torch.set_num_threads(1)
quick = "--quick" in sys.argv
torch.manual_seed(0)
net = torch.nn.Sequential(
    torch.nn.Linear(11, 256), torch.nn.Tanh(),
    torch.nn.Linear(256, 256), torch.nn.Tanh(),
    torch.nn.Linear(256, 2),
)
log_std = torch.nn.Parameter(torch.full((2,), -0.5))
opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-3)
obs = torch.rand(10_000, 11) * 2 - 1
act = torch.rand(10_000, 2) * 2 - 1


def step():
    idx = torch.randint(0, obs.shape[0], (256,))
    x, y = obs[idx], act[idx]
    mu = net(x)
    ls = log_std.clamp(-5.0, 4.0)
    loss = (0.5 * ((y - mu) / ls.exp()) ** 2).sum(1).mean() + ls.sum()
    opt.zero_grad()
    loss.backward()
    opt.step()


for _ in range(20):
    step()
rates = []
for _ in range(3 if quick else 5):
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < (0.4 if quick else 2.0):
        step()
        n += 1
    rates.append(n * 256 / (time.perf_counter() - t))
rates.sort()
print("samples_per_second", rates[len(rates) // 2])

x1 = torch.rand(1, 11)
lat = []
with torch.no_grad():
    for _ in range(2000 if quick else 20000):
        t = time.perf_counter()
        net(x1)
        lat.append((time.perf_counter() - t) * 1e6)
lat.sort()
print("latency_us", lat[len(lat) // 2])
