import sys
from pathlib import Path
from ipao.validate_dose import ValidateSettings, validate_dose
from ipao.dose.engine import engine_options
for sc in [float(x) for x in sys.argv[1:]]:
    opts = engine_options("pencil-v2-halo").with_(mcs_scale=sc, name=f"pencil-v2-halo+mcs{sc:g}")
    s = ValidateSettings(plan="4dro", plan_in_water=True, out_dir=Path(f'/tmp/halo/vd_mcs{sc:g}'), ipao_engine=opts, progress=False)
    try:
        r = validate_dose("/work/v1data/P101.h5", s)
    except TypeError:
        pass
    print(sc, "done", flush=True)
