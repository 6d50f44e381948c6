import sys; from pathlib import Path
sys.path.insert(0, sys.argv[3] + "/evaluation")
from speed_benchmark import reference_cache
from carttrack.data import load_dataset
from carttrack.cache import default_cache_dir
ds = load_dataset(Path("/work/shared/egocart"))
reference_cache(ds, default_cache_dir(), 4, Path(sys.argv[1]), geometry=sys.argv[2] != "nogeo")
