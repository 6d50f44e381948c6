# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
import cProfile, pstats, cv2, time
from carttrack.data import load_dataset
from carttrack.geometry.local_features import SiftExtractor
cv2.setNumThreads(1)
v = load_dataset("/work/shared/egocart").video(4)
ex = SiftExtractor()
imgs = [ex.read_grey(p, n) for p, n in zip(v.image_paths[:100], v.names[:100])]
ex.detect(imgs[0])
pr = cProfile.Profile(); pr.enable()
for im in imgs: ex.detect(im)
pr.disable()
pstats.Stats(pr).sort_stats("tottime").print_stats(8)
c0 = time.process_time()
for im in imgs: ex._sift.detectAndCompute(im, None)
print("detectAndCompute only CPU ms/img", (time.process_time() - c0) * 10)
c0 = time.process_time()
for p, n in zip(v.image_paths[:100], v.names[:100]): ex.read_grey(p, n)
print("read_grey CPU ms/img", (time.process_time() - c0) * 10)
