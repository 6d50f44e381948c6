"""Cost of one training step (forward + backward + Adam) of PoseNet's fine-tuned top from block 11 vs 15,
batch 64, 2 torch threads: the ratio scales the measured finetune_from=15 training time."""
import time, numpy as np, torch
from carttrack.features import EfficientNetLite0
from carttrack.localizers.finetune import make_finetune_net
torch.set_num_threads(2)
m = EfficientNetLite0(backend="torch").model()
for block, shape in ((15, (192, 4, 8)), (11, (112, 9, 16)), (15, (192, 4, 8)), (11, (112, 9, 16))):
    net = make_finetune_net(m, block, shape, 32, 512, 0.3, np.zeros(2), np.ones(2))
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    x = torch.randn(64, int(np.prod(shape))); y = torch.randn(64, 4)
    for it in range(13):
        if it == 3: t0, c0 = time.perf_counter(), time.process_time()
        loss = ((net(x) - y) ** 2).mean(); opt.zero_grad(); loss.backward(); opt.step()
    print(f"block {block}: {(time.perf_counter()-t0)/10*1000:.0f} ms wall, {(time.process_time()-c0)/10*1000:.0f} ms CPU per step of 64", flush=True)
