# Summary table of eval/experiments/bad_meshes/faust.jsonl (docs/RESULTS.md "Badly shaped meshes").
# Usage: python3 eval/experiments/bad_meshes_summary.py eval/experiments/bad_meshes/faust.jsonl
import json,sys,statistics as st
rows=[json.loads(l) for l in open(sys.argv[1])]
print("shape level seed  n  max_angle area_ratio mass_ratio max|W| | before: ok first_res ms | after: laplacian runs residual eigen_ms")
for d in rows:
    a=d['after']; b=d['before']; q=d['quality']
    print(f"{d['shape']} {d['level']} {d['seed']} {d['vertices']} {q['max_angle_deg']:.2f} {q['face_area_ratio']:.1e} {d['mass_ratio']:.1e} {d['max_abs_w']:.1e} | {'ok  ' if b['ok'] else 'FAIL'} {b['first_residual'] or float('nan'):.1e} {b['ms']:.0f} | {a.get('laplacian')} {len(a.get('attempts',[]))} {a.get('residual',float('nan')):.1e} {a.get('eigen_ms',0):.0f}")
print()
for lv in sorted(set(d['level'] for d in rows)):
    r=[d for d in rows if d['level']==lv]
    bf=sum(not d['before']['ok'] for d in r); af=sum(not d['after']['ok'] for d in r)
    fb=sum(d['after'].get('laplacian')=='robust' for d in r)
    print(f"level {lv} (fine {r[0]['fine']:.0e}, caps {r[0]['cap_angle_deg']}): {len(r)} meshes, refused before {bf}, refused after {af}, robust fallback {fb}")
n=len(rows); print(f"all: {n} meshes, refused before {sum(not d['before']['ok'] for d in rows)}, after {sum(not d['after']['ok'] for d in rows)}")
ok=[d for d in rows if d['after'].get('laplacian')=='cotan']; fb=[d for d in rows if d['after'].get('laplacian')=='robust']
if ok: print(f"eigen phase, cotan at the first run: median {st.median(d['after']['eigen_ms'] for d in ok):.0f} ms ({len(ok)})")
if fb:
    print(f"eigen phase with the fallback (refused cotan run + robust Laplacian + its solve): median {st.median(d['after']['eigen_ms'] for d in fb):.0f} ms ({len(fb)})")
    print(f"  of which the refused cotan run: median {st.median(d['after']['attempts'][0]['ms'] for d in fb):.0f} ms; robust run(s): median {st.median(sum(x['ms'] for x in d['after']['attempts'][1:]) for d in fb):.0f} ms")
    bfail=[d for d in rows if not d['before']['ok']]
    if bfail: print(f"before, the refusal itself (three cotan runs): median {st.median(d['before']['ms'] for d in bfail):.0f} ms ({len(bfail)})")
# predictor: residual ~ c * max|W| * sqrt(mass ratio)
import math
cs=[d['before']['first_residual']/(d['max_abs_w']*math.sqrt(d['mass_ratio'])) for d in rows if d['before']['first_residual']]
print(f"first cotan run's residual / (max|W| sqrt(mass ratio)): median {st.median(cs):.1e}, range {min(cs):.1e} .. {max(cs):.1e}")
