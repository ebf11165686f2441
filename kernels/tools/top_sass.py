import csv, sys
rows = list(csv.reader(open(sys.argv[1], errors="replace")))
# find header row
h = next(i for i, r in enumerate(rows) if any("Source" == c for c in r))
hdr = rows[h]
print([c for c in hdr][:40])
si = next(i for i, c in enumerate(hdr) if "Warp Stall Sampling (All" in c)
src = hdr.index("Source")
data = []
for r in rows[h + 1:]:
    if len(r) <= si: continue
    try: v = float(r[si].replace(",", ""))
    except ValueError: continue
    data.append((v, r[0], r[src]))
tot = sum(v for v, *_ in data)
print("total samples", tot, "instructions", len(data))
for v, a, s in sorted(data, reverse=True)[:45]:
    print(f"{v:8.0f} {100*v/tot:5.1f}% {a} {s[:110]}")
