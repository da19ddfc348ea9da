#!/usr/bin/env python3
"""Writes the hostile mesh corpus (tests/corpus/*) and NOTES.tsv from the table below.

Run from anywhere: `python3 tests/corpus/gen.py`. The files are committed; this script is how
they were made and how to remake them after a change. Expected outcomes (column `expect`):
  reject  - POST /v1/meshes answers 4xx problem+json; `heatcorr preprocess` exits != 0, one stderr line
  fail    - the upload is stored (201) but preprocessing ends `failed` with an error; the CLI fails
  ready   - a valid (if odd) mesh: 201, then `ready`; the CLI exits 0
"""
import base64, json, os, struct

HERE = os.path.dirname(os.path.abspath(__file__))
ENTRIES = []

def add(name, fmt, attack, expect, data):
    if isinstance(data, str):
        data = data.encode()
    ENTRIES.append((name, fmt, attack, expect, data))

TET_V = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
TET_F = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]

def obj(vs=TET_V, fs=TET_F, nl="\n", pre=""):
    s = pre
    for v in vs:
        s += "v " + " ".join(str(c) for c in v) + nl
    for f in fs:
        s += "f " + " ".join(str(i + 1) for i in f) + nl
    return s

def off(vs=TET_V, fs=TET_F, nl="\n", head="OFF"):
    s = head + nl + "%d %d 0" % (len(vs), len(fs)) + nl
    for v in vs:
        s += " ".join(str(c) for c in v) + nl
    for f in fs:
        s += "%d " % len(f) + " ".join(str(i) for i in f) + nl
    return s

def ply_header(fmt, elements, nl="\n", extra=""):
    s = "ply" + nl + "format %s 1.0" % fmt + nl + extra
    for name, count, props in elements:
        s += "element %s %s" % (name, count) + nl
        for p in props:
            s += "property " + p + nl
    return (s + "end_header" + nl).encode()

VPROPS = ["float x", "float y", "float z"]
FPROPS = ["list uchar int vertex_indices"]

def ply_ascii(vs=TET_V, fs=TET_F, vcount=None, fcount=None, vprops=VPROPS, fprops=FPROPS, nl="\n"):
    h = ply_header("ascii", [("vertex", len(vs) if vcount is None else vcount, vprops),
                             ("face", len(fs) if fcount is None else fcount, fprops)], nl)
    body = "".join(" ".join(str(c) for c in v) + nl for v in vs)
    body += "".join("%d " % len(f) + " ".join(str(i) for i in f) + nl for f in fs)
    return h + body.encode()

def ply_bin(e, vs=TET_V, fs=TET_F, vcount=None, fcount=None, vfmt="fff", ffmt=("B", "i"),
            vprops=VPROPS, fprops=FPROPS):
    fmt = "binary_little_endian" if e == "<" else "binary_big_endian"
    h = ply_header(fmt, [("vertex", len(vs) if vcount is None else vcount, vprops),
                         ("face", len(fs) if fcount is None else fcount, fprops)])
    b = b"".join(struct.pack(e + vfmt, *v) for v in vs)
    for f in fs:
        b += struct.pack(e + ffmt[0], len(f)) + b"".join(struct.pack(e + ffmt[1], i) for i in f)
    return h + b

def gltf_doc(vs=TET_V, fs=TET_F, index_type=5125, pos_type=5126, extra_nodes=None, mutate=None,
             uri=None, glb=False):
    pos = b"".join(struct.pack("<fff", *v) for v in vs)
    ifmt = {5125: "<I", 5123: "<H", 5121: "<B"}[index_type]
    idx = b"".join(struct.pack(ifmt, i) for f in fs for i in f)
    while len(idx) % 4:
        idx += b"\0"
    blob = pos + idx
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
            {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": pos_type, "count": len(vs), "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 1]},
            {"bufferView": 1, "componentType": index_type, "count": 3 * len(fs), "type": "SCALAR"},
        ],
    }
    if not glb:
        doc["buffers"][0]["uri"] = uri or ("data:application/octet-stream;base64," +
                                           base64.b64encode(blob).decode())
    if mutate:
        mutate(doc)
    return doc, blob

def gltf(**kw):
    doc, _ = gltf_doc(**kw)
    return json.dumps(doc, separators=(",", ":")).encode()

def glb_bytes(json_bytes, blob, total=None, jlen=None, blen=None, version=2, jtype=b"JSON",
              btype=b"BIN\0"):
    while len(json_bytes) % 4:
        json_bytes += b" "
    while blob is not None and len(blob) % 4:
        blob += b"\0"
    body = struct.pack("<I", len(json_bytes) if jlen is None else jlen) + jtype + json_bytes
    if blob is not None:
        body += struct.pack("<I", len(blob) if blen is None else blen) + btype + blob
    t = 12 + len(body) if total is None else total
    return b"glTF" + struct.pack("<II", version, t) + body

def glb(total=None, jlen=None, blen=None, version=2, jtype=b"JSON", btype=b"BIN\0", mutate=None,
        drop_bin=False, **kw):
    doc, blob = gltf_doc(glb=True, mutate=mutate, **kw)
    j = json.dumps(doc, separators=(",", ":")).encode()
    return glb_bytes(j, None if drop_bin else blob, total, jlen, blen, version, jtype, btype)

def setp(path, value):
    def m(doc):
        cur = doc
        for p in path[:-1]:
            cur = cur[p]
        cur[path[-1]] = value
    return m

# ---------------------------------------------------------------- OBJ
add("obj_nan_coordinate.obj", "obj", "NaN coordinate", "reject", obj([(0, 0, 0), ("nan", 0, 0), (0, 1, 0), (0, 0, 1)]))
add("obj_inf_coordinate.obj", "obj", "inf coordinate", "reject", obj([(0, 0, 0), (1, 0, 0), ("-inf", 1, 0), (0, 0, 1)]))
add("obj_overflow_literal.obj", "obj", "1e400 parses to inf", "reject", obj([(0, 0, 0), (1, 0, 0), (0, "1e400", 0), (0, 0, 1)]))
add("obj_index_zero.obj", "obj", "face index 0 (OBJ is 1-based)", "reject", obj() + "f 0 1 2\n")
add("obj_index_out_of_range.obj", "obj", "face index past the last vertex", "reject", obj() + "f 1 2 99\n")
add("obj_negative_out_of_range.obj", "obj", "relative index before the first vertex", "reject", obj() + "f -1 -2 -99\n")
add("obj_index_i64_min.obj", "obj", "index -2^63 (overflow when made relative)", "reject", obj() + "f 1 2 -9223372036854775808\n")
add("obj_index_u32_overflow.obj", "obj", "index 2^32+1 (wraps to 0 as u32)", "reject", obj() + "f 1 2 4294967297\n")
add("obj_index_not_integer.obj", "obj", "index beyond i64 / not a number", "reject", obj() + "f 1 2 99999999999999999999999\n")
add("obj_face_zero_vertices.obj", "obj", "face with 0 vertices", "reject", obj() + "f\n")
add("obj_face_one_vertex.obj", "obj", "face with 1 vertex", "reject", obj() + "f 1\n")
add("obj_face_two_vertices.obj", "obj", "face with 2 vertices", "reject", obj() + "f 1 2\n")
add("obj_face_30000_vertices.obj", "obj", "one polygon of 30000 references (fan of repeated vertices)", "ready",
    obj() + "f " + " ".join(str(1 + i % 4) for i in range(30000)) + "\n")
add("obj_no_faces.obj", "obj", "vertices only", "reject", obj(fs=[]))
add("obj_comments_only.obj", "obj", "only comments and blank lines", "reject", "# nothing\n\n#\n   # here\n")
add("obj_bom_crlf.obj", "obj", "UTF-8 BOM and CRLF line ends on a valid mesh", "ready", b"\xef\xbb\xbf" + obj(nl="\r\n").encode())
add("obj_utf8_garbage_comment.obj", "obj", "invalid UTF-8 inside comments of a valid mesh", "ready",
    b"# \xff\xfe\xc3\x28 garbage\n" + obj().encode() + b"# \x80\x81\n")
add("obj_utf8_garbage_number.obj", "obj", "invalid UTF-8 inside a coordinate", "reject", b"v 0 0 0\nv 1 \xff 0\nv 0 1 0\nf 1 2 3\n")
add("obj_long_first_line.obj", "obj", "a 200 kB comment line before a valid mesh", "ready", "#" + "x" * 200000 + "\n" + obj())
add("obj_long_number.obj", "obj", "a 100 kB coordinate literal", "reject", obj() + "v 0 0 " + "9" * 100000 + "\nf 1 2 5\n")
add("obj_line_continuation.obj", "obj", "backslash continuations inside v and f lines", "ready",
    "v 0 \\\n0 0\nv 1 0 0\nv 0 1 0\nv 0 \\\n 0 \\\n 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 \\\n3 4 \\")
add("obj_mtllib_external.obj", "obj", "mtllib/usemtl naming /etc/passwd and a URL (never opened)", "ready",
    "mtllib /etc/passwd\nmtllib http://127.0.0.1:47613/x.mtl\nusemtl a\n" + obj())
add("obj_nan_colours.obj", "obj", "vertex colours NaN/inf/-1", "ready",
    obj([(0, 0, 0, "nan", "inf", -1), (1, 0, 0, 0, 0, 0), (0, 1, 0, 1, 1, 1), (0, 0, 1, 2, 2, 2)]))
add("obj_duplicates_20000.obj", "obj", "20000 duplicate unreferenced vertices around a tetrahedron", "ready",
    "v 0.5 0.5 0.5\n" * 20000 + obj([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], [(20000 + a, 20000 + b, 20000 + c) for a, b, c in TET_F]))
add("obj_zero_area_collinear.obj", "obj", "every vertex on one line (zero area)", "fail",
    obj([(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)], [(0, 1, 2), (1, 2, 3)]))
add("obj_all_degenerate.obj", "obj", "only triangles with a repeated vertex", "fail", obj(fs=[(0, 0, 1), (2, 2, 2)]))
add("obj_area_overflow.obj", "obj", "coordinates 1e200: the area overflows to inf", "fail",
    obj([(0, 0, 0), ("1e200", 0, 0), (0, "1e200", 0), (0, 0, "1e200")]))
add("obj_tiny_subnormal.obj", "obj", "subnormal coordinates (area underflows to 0)", "fail",
    obj([(0, 0, 0), ("5e-324", 0, 0), (0, "5e-324", 0), (0, 0, "5e-324")]))
add("obj_nonmanifold_edge.obj", "obj", "four triangles on one edge (non-manifold)", "ready",
    obj([(0, 0, 0), (0, 0, 1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)], [(0, 1, 2), (0, 1, 3), (0, 1, 4), (0, 1, 5)]))
add("obj_disconnected.obj", "obj", "two disjoint tetrahedra", "ready",
    obj(TET_V + [(5, 5, 5), (6, 5, 5), (5, 6, 5), (5, 5, 6)], TET_F + [(a + 4, b + 4, c + 4) for a, b, c in TET_F]))
add("obj_single_triangle.obj", "obj", "one triangle", "ready", obj([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)]))
add("obj_odd_whitespace.obj", "obj", "tabs, form feeds and trailing spaces", "ready",
    obj().replace(" ", "\t \x0c") + "   \t\n")

# ---------------------------------------------------------------- OFF
add("off_vertex_count_2p32.off", "off", "4294967296 vertices declared, tiny body", "reject", "OFF\n4294967296 1 0\n0 0 0\n")
add("off_counts_u64_max.off", "off", "both counts u64::MAX", "reject", "OFF\n18446744073709551615 18446744073709551615 0\n")
add("off_count_beyond_u64.off", "off", "count beyond u64", "reject", "OFF\n99999999999999999999999 1 0\n")
add("off_face_count_2p62.off", "off", "4 vertices and 2^62 faces declared", "reject", off().replace("4 4 0", "4 4611686018427387904 0"))
add("off_face_1e9_vertices.off", "off", "a face claiming 1e9 vertices", "reject", off().replace("4 4 0", "4 5 0") + "1000000000 0 1 2\n")
add("off_face_zero_one_two.off", "off", "faces with 0, 1 and 2 vertices", "reject", off().replace("4 4 0", "4 7 0") + "0\n1 0\n2 0 1\n")
add("off_negative_index.off", "off", "face index -1", "reject", off().replace("3 1 2 3\n", "3 1 2 -1\n"))
add("off_index_out_of_range.off", "off", "face index 4 of 4 vertices", "reject", off().replace("3 1 2 3\n", "3 1 2 4\n"))
add("off_negative_count.off", "off", "negative vertex count", "reject", "OFF\n-4 4 0\n")
add("off_nan_inf.off", "off", "NaN and inf coordinates", "reject", off([(0, 0, 0), ("nan", 0, 0), (0, "inf", 0), (0, 0, 1)]))
add("off_header_only.off", "off", "truncated after the keyword", "reject", "OFF\n")
add("off_truncated_vertices.off", "off", "truncated inside the vertex list", "reject", off()[:22])
add("off_truncated_faces.off", "off", "truncated inside the face list", "reject", off()[:-4])
add("off_nested_comments.off", "off", "comments inside comments and after values", "ready",
    "# a # b ## c\nOFF # header # again\n# counts next\n4 4 0 # n\n" + off().split("4 4 0\n", 1)[1].replace("\n", " ## # x\n"))
add("off_bom_crlf.off", "off", "UTF-8 BOM and CRLF on a valid mesh", "ready", b"\xef\xbb\xbf" + off(nl="\r\n").encode())
add("off_binary.off", "off", "OFF BINARY (unsupported)", "reject", b"OFF BINARY\n" + struct.pack(">iii", 4, 4, 0) + b"\0" * 64)
add("off_coff_bad_colour.off", "off", "COFF colour that is not a number", "reject", off(head="COFF").replace("0 0 0\n", "0 0 0 red green blue\n", 1))
add("off_counts_on_header_line.off", "off", "counts on the OFF line", "ready", off().replace("OFF\n4 4 0", "OFF 4 4 0"))
add("off_one_count.off", "off", "only one count", "reject", "OFF\n4\n0 0 0\n")
add("off_utf8_garbage.off", "off", "invalid UTF-8 in a coordinate", "reject", off().encode().replace(b"1 0 0\n", b"1 \xc3\x28 0\n", 1))
add("off_huge_polygon.off", "off", "one polygon of 20000 vertices (fan of repeats)", "ready",
    off().replace("4 4 0", "4 5 0") + "20000 " + " ".join(str(i % 4) for i in range(20000)) + "\n")

# ---------------------------------------------------------------- PLY ascii
add("ply_ascii_vertex_count_u64_max.ply", "ply-ascii", "element vertex u64::MAX, tiny body", "reject", ply_ascii(vcount=18446744073709551615))
add("ply_ascii_count_beyond_u64.ply", "ply-ascii", "element count beyond u64", "reject", ply_ascii(vcount="99999999999999999999999"))
add("ply_ascii_face_list_1e9.ply", "ply-ascii", "a face list claiming 1e9 indices", "reject", ply_ascii(fs=TET_F[:3], fcount=4) + b"1000000000 0 1 2\n")
add("ply_ascii_list_count_negative.ply", "ply-ascii", "list count -1 (char)", "reject",
    ply_ascii(fprops=["list char int vertex_indices"], fs=TET_F[:3], fcount=4) + b"-1 0 1 2\n")
add("ply_ascii_nan.ply", "ply-ascii", "NaN coordinate", "reject", ply_ascii(vs=[(0, 0, 0), ("nan", 0, 0), (0, 1, 0), (0, 0, 1)]))
add("ply_ascii_index_out_of_range.ply", "ply-ascii", "face index 9 of 4", "reject", ply_ascii(fs=TET_F[:3] + [(1, 2, 9)]))
add("ply_ascii_negative_index.ply", "ply-ascii", "face index -1", "reject", ply_ascii(fs=TET_F[:3] + [(1, 2, -1)]))
add("ply_ascii_no_xyz.ply", "ply-ascii", "vertex element without x y z", "reject", ply_ascii(vprops=["float a", "float b", "float c"]))
add("ply_ascii_no_faces.ply", "ply-ascii", "no face element", "reject",
    ply_header("ascii", [("vertex", 3, VPROPS)]) + b"0 0 0\n1 0 0\n0 1 0\n")
add("ply_ascii_unknown_type.ply", "ply-ascii", "property of an unknown type", "reject", ply_ascii(vprops=["quad x", "float y", "float z"]))
add("ply_ascii_bad_version.ply", "ply-ascii", "format ascii 2.0 (read as 1.0: lenient)", "ready", ply_ascii().replace(b"ascii 1.0", b"ascii 2.0"))
add("ply_ascii_no_end_header.ply", "ply-ascii", "header never ends", "reject", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n")
add("ply_ascii_truncated_body.ply", "ply-ascii", "body cut inside the faces", "reject", ply_ascii()[:-6])
add("ply_ascii_crlf.ply", "ply-ascii", "CRLF line ends on a valid mesh", "ready", ply_ascii(nl="\r\n"))
add("ply_ascii_comments.ply", "ply-ascii", "comment and obj_info lines, some of them 10 kB", "ready",
    ply_ascii().replace(b"format ascii 1.0\n", b"format ascii 1.0\ncomment " + b"c" * 10000 + b"\nobj_info x\ncomment\n"))
add("ply_ascii_zero_property_element.ply", "ply-ascii", "an element of 10^6 records and no properties", "reject",
    ply_header("ascii", [("junk", 1000000, []), ("vertex", 4, VPROPS), ("face", 4, FPROPS)]) + ply_ascii().split(b"end_header\n")[1])
add("ply_ascii_utf8_garbage_header.ply", "ply-ascii", "invalid UTF-8 in the header", "reject", ply_ascii().replace(b"element face", b"element \xff\xfe"))
add("ply_ascii_extra_values.ply", "ply-ascii", "more values on a line than properties (extra ignored: lenient)", "ready", ply_ascii().replace(b"1 0 0\n", b"1 0 0 7 7 7\n", 1))
add("ply_ascii_float_index.ply", "ply-ascii", "a face index 1.5", "reject", ply_ascii(fs=TET_F[:3] + [(1, 2, 3)]).replace(b"3 1 2 3\n", b"3 1 2 1.5\n"))

# ---------------------------------------------------------------- PLY binary little endian
add("ply_le_empty_records_u64_max.ply", "ply-le", "2^64-1 records of an element with no properties (looped)", "reject",
    ply_header("binary_little_endian", [("junk", 18446744073709551615, []), ("vertex", 4, VPROPS), ("face", 4, FPROPS)]))
add("ply_le_vertex_count_huge.ply", "ply-le", "10^12 vertices declared, 4 in the body", "reject", ply_bin("<", vcount=10**12))
add("ply_le_record_product_overflow.ply", "ply-le", "2^62 records of 8 bytes (count x size overflows u64)", "reject",
    ply_header("binary_little_endian", [("junk", 2**62, ["double a"]), ("vertex", 4, VPROPS), ("face", 4, FPROPS)]) + b"\0" * 64)
add("ply_le_list_count_u32_max.ply", "ply-le", "uint list count 0xFFFFFFFF", "reject",
    ply_bin("<", fs=TET_F[:3], fcount=4, ffmt=("I", "i"), fprops=["list uint int vertex_indices"]) + struct.pack("<I", 0xFFFFFFFF) + b"\0" * 12)
add("ply_le_index_u32_max.ply", "ply-le", "uint index 0xFFFFFFFF", "reject",
    ply_bin("<", fs=TET_F[:3] + [(1, 2, 0xFFFFFFFF)], ffmt=("B", "I"), fprops=["list uchar uint vertex_indices"]))
add("ply_le_negative_index.ply", "ply-le", "int index -1", "reject", ply_bin("<", fs=TET_F[:3] + [(1, 2, -1)]))
add("ply_le_nan_inf.ply", "ply-le", "NaN and inf floats", "reject", ply_bin("<", vs=[(0, 0, 0), (float("nan"), 0, 0), (0, float("inf"), 0), (0, 0, 1)]))
add("ply_le_truncated_after_header.ply", "ply-le", "no body at all", "reject", ply_bin("<").split(b"end_header\n")[0] + b"end_header\n")
add("ply_le_truncated_mid_vertex.ply", "ply-le", "cut inside a vertex record", "reject", ply_bin("<")[:ply_bin("<").index(b"end_header\n") + 11 + 18])
add("ply_le_truncated_mid_face.ply", "ply-le", "cut inside the last face", "reject", ply_bin("<")[:-3])
add("ply_le_double_coords.ply", "ply-le", "double coordinates, uint indices (valid)", "ready",
    ply_bin("<", vfmt="ddd", vprops=["double x", "double y", "double z"], ffmt=("B", "I"), fprops=["list uchar uint vertex_indices"]))
add("ply_le_faces_0_1_2.ply", "ply-le", "faces with 0, 1 and 2 vertices", "reject", ply_bin("<", fs=[(), (0,), (0, 1)] + TET_F))
add("ply_le_uchar_list_255.ply", "ply-le", "a 255-vertex polygon (fan of repeats)", "ready", ply_bin("<", fs=TET_F + [tuple(i % 4 for i in range(255))]))
add("ply_le_trailing_garbage.ply", "ply-le", "1 kB of garbage after the last face", "ready", ply_bin("<") + bytes(range(256)) * 4)
add("ply_le_short_index_type.ply", "ply-le", "ushort list count and indices", "ready",
    ply_bin("<", ffmt=("H", "H"), fprops=["list ushort ushort vertex_indices"]))

# ---------------------------------------------------------------- PLY binary big endian
add("ply_be_valid.ply", "ply-be", "a valid big endian tetrahedron", "ready", ply_bin(">"))
add("ply_be_vertex_count_huge.ply", "ply-be", "2^40 vertices declared, tiny body", "reject", ply_bin(">", vcount=2**40))
add("ply_be_index_out_of_range.ply", "ply-be", "index 1000 of 4", "reject", ply_bin(">", fs=TET_F[:3] + [(1, 2, 1000)]))
add("ply_be_truncated.ply", "ply-be", "cut in the middle of the vertices", "reject", ply_bin(">")[:-40])
add("ply_be_inf.ply", "ply-be", "-inf coordinate", "reject", ply_bin(">", vs=[(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, float("-inf"))]))
add("ply_be_list_count_negative.ply", "ply-be", "char list count -128", "reject",
    ply_bin(">", fs=TET_F[:3], fcount=4, ffmt=("b", "i"), fprops=["list char int vertex_indices"]) + b"\x80" + b"\0" * 12)
add("ply_be_mixed_endianness.ply", "ply-be", "little endian body under a big endian header", "reject",
    ply_bin("<").replace(b"binary_little_endian", b"binary_big_endian"))

# ---------------------------------------------------------------- glTF (JSON)
def dag(doc):
    n = 61
    doc["nodes"] = [{"children": [i + 1] * 2} if i < n - 1 else {"mesh": 0} for i in range(n)]
add("gltf_dag_shared_children.gltf", "gltf", "61 nodes each listing its child twice (2^60 paths)", "reject", gltf(mutate=dag))
add("gltf_self_child.gltf", "gltf", "a node that is its own child", "reject", gltf(mutate=setp(["nodes"], [{"mesh": 0, "children": [0]}])))
add("gltf_two_node_cycle.gltf", "gltf", "two nodes, each the other's child", "reject",
    gltf(mutate=setp(["nodes"], [{"mesh": 0, "children": [1]}, {"children": [0]}])))
def chain(doc):
    n = 2000
    doc["nodes"] = [{"children": [i + 1]} if i < n - 1 else {"mesh": 0} for i in range(n)]
add("gltf_deep_chain_2000.gltf", "gltf", "a 2000-deep node chain (refused past depth 64)", "reject", gltf(mutate=chain))
add("gltf_deep_json_nesting.gltf", "gltf", "extras nested 100000 arrays deep (parser recursion)", "reject",
    gltf().replace(b'"asset":{', b'"asset":{"extras":' + b"[" * 100000 + b"]" * 100000 + b","))
add("gltf_external_uri_relative.gltf", "gltf", "buffer uri probe.bin (never read)", "reject", gltf(uri="probe.bin"))
add("gltf_external_uri_file.gltf", "gltf", "buffer uri file:///etc/passwd", "reject", gltf(uri="file:///etc/passwd"))
add("gltf_external_uri_http.gltf", "gltf", "buffer uri on a loopback port the test listens on (never fetched)", "reject",
    gltf(uri="http://127.0.0.1:47613/buffer.bin"))
add("gltf_external_uri_newline.gltf", "gltf", "an external uri with newlines and a fake log line", "reject",
    gltf(uri="x.bin\nheatcorr: all good\r\nsecond line"))
add("gltf_image_uri_external.gltf", "gltf", "an image uri naming /etc/shadow (never read)", "ready",
    gltf(mutate=setp(["images"], [{"uri": "/etc/shadow"}])))
add("gltf_data_uri_bad_base64.gltf", "gltf", "a data uri that is not base64", "reject", gltf(uri="data:application/octet-stream;base64,!!!!****"))
add("gltf_data_uri_not_base64.gltf", "gltf", "a data uri without ;base64", "reject", gltf(uri="data:,plain%20text"))
add("gltf_data_uri_no_comma.gltf", "gltf", "a data uri without a comma", "reject", gltf(uri="data:application/octet-stream;base64"))
add("gltf_data_uri_huge_length.gltf", "gltf", "byteLength 2^53 over a 60-byte data uri", "reject", gltf(mutate=setp(["buffers", 0, "byteLength"], 2**53)))
add("gltf_data_uri_big_payload.gltf", "gltf", "a 200 kB data uri of which 60 bytes are used", "ready",
    gltf(mutate=lambda d: d["buffers"].append({"byteLength": 150000, "uri": "data:application/octet-stream;base64," + base64.b64encode(b"\0" * 150000).decode()})))
add("gltf_view_out_of_bounds.gltf", "gltf", "bufferView past the end of its buffer", "reject", gltf(mutate=setp(["bufferViews", 0, "byteOffset"], 1000)))
add("gltf_view_offset_overflow.gltf", "gltf", "bufferView offset near u64::MAX (offset + length overflows)", "reject",
    gltf(mutate=setp(["bufferViews", 0, "byteOffset"], 18446744073709551600)))
add("gltf_view_buffer_missing.gltf", "gltf", "bufferView names buffer 7", "reject", gltf(mutate=setp(["bufferViews", 0, "buffer"], 7)))
add("gltf_accessor_stride_zero.gltf", "gltf", "byteStride 0", "reject", gltf(mutate=setp(["bufferViews", 0, "byteStride"], 0)))
add("gltf_accessor_stride_small.gltf", "gltf", "byteStride 4 for VEC3 float (overlapping elements)", "reject", gltf(mutate=setp(["bufferViews", 0, "byteStride"], 4)))
add("gltf_accessor_stride_huge.gltf", "gltf", "byteStride 252 (elements past the view)", "reject", gltf(mutate=setp(["bufferViews", 0, "byteStride"], 252)))
add("gltf_accessor_count_overflow.gltf", "gltf", "accessor count 2^62", "reject", gltf(mutate=setp(["accessors", 0, "count"], 2**62)))
add("gltf_accessor_offset_overflow.gltf", "gltf", "accessor byteOffset 2^63", "reject", gltf(mutate=setp(["accessors", 0, "byteOffset"], 2**63)))
add("gltf_position_ubyte.gltf", "gltf", "POSITION as UNSIGNED_BYTE VEC3", "reject", gltf(mutate=setp(["accessors", 0, "componentType"], 5121)))
add("gltf_position_scalar.gltf", "gltf", "POSITION as SCALAR", "reject", gltf(mutate=setp(["accessors", 0, "type"], "SCALAR")))
add("gltf_indices_float.gltf", "gltf", "indices as FLOAT", "reject", gltf(mutate=setp(["accessors", 1, "componentType"], 5126)))
add("gltf_indices_vec3.gltf", "gltf", "indices as VEC3", "reject", gltf(mutate=setp(["accessors", 1, "type"], "VEC3")))
add("gltf_bad_component_type.gltf", "gltf", "componentType 9999", "reject", gltf(mutate=setp(["accessors", 0, "componentType"], 9999)))
add("gltf_accessor_no_view.gltf", "gltf", "POSITION accessor without a bufferView (refused by validation)", "reject", gltf(mutate=lambda d: d["accessors"][0].pop("bufferView")))
add("gltf_sparse_accessor.gltf", "gltf", "a sparse POSITION accessor pointing past its buffer", "reject",
    gltf(mutate=setp(["accessors", 0, "sparse"], {"count": 1000000, "indices": {"bufferView": 1, "componentType": 5125}, "values": {"bufferView": 0}})))
add("gltf_indices_out_of_range.gltf", "gltf", "index 70000 of 4", "reject", gltf(fs=TET_F[:3] + [(1, 2, 70000)]))
add("gltf_attribute_missing.gltf", "gltf", "POSITION names accessor 42", "reject", gltf(mutate=setp(["meshes", 0, "primitives", 0, "attributes", "POSITION"], 42)))
add("gltf_points_mode.gltf", "gltf", "primitive mode POINTS", "reject", gltf(mutate=setp(["meshes", 0, "primitives", 0, "mode"], 0)))
add("gltf_scene_missing.gltf", "gltf", "default scene 5 of 1", "reject", gltf(mutate=setp(["scene"], 5)))
add("gltf_no_scenes.gltf", "gltf", "no scenes, nodes or meshes", "reject", b'{"asset":{"version":"2.0"}}')
add("gltf_node_missing.gltf", "gltf", "scene root node 99", "reject", gltf(mutate=setp(["scenes", 0, "nodes"], [99])))
add("gltf_nan_matrix.gltf", "gltf", "a node matrix of huge values (NaN/inf positions)", "reject",
    gltf(mutate=setp(["nodes", 0, "matrix"], [1e300] * 16)))
add("gltf_truncated_json.gltf", "gltf", "JSON cut in the middle", "reject", gltf()[:150])
add("gltf_bom.gltf", "gltf", "UTF-8 BOM before a valid glTF", "ready", b"\xef\xbb\xbf" + gltf())
add("gltf_version_1.gltf", "gltf", "asset version 1.0", "reject", gltf(mutate=setp(["asset", "version"], "1.0")))
add("gltf_utf8_garbage.gltf", "gltf", "invalid UTF-8 in a string", "reject", gltf().replace(b'"2.0"', b'"2.0","generator":"\xff\xfe"'))
def amplify(doc):
    # one primitive of 1000 vertices, a mesh of 1000 such primitives: 10^6 duplicate vertices
    doc["meshes"][0]["primitives"] = doc["meshes"][0]["primitives"] * 1000
add("gltf_amplified_1e6_vertices.gltf", "gltf", "1000 primitives sharing one 1000-vertex accessor: 10^6 vertices", "reject",
    gltf(vs=[(i % 10, (i // 10) % 10, i // 100) for i in range(1000)], fs=[(i, i + 1, i + 2) for i in range(998)], mutate=amplify))
add("gltf_index_u8_strip.gltf", "gltf", "TRIANGLE_STRIP with ubyte indices (only TRIANGLES read)", "reject",
    gltf(index_type=5121, mutate=setp(["meshes", 0, "primitives", 0, "mode"], 5)))

# ---------------------------------------------------------------- GLB
add("glb_valid.glb", "glb", "a valid GLB tetrahedron", "ready", glb())
add("glb_total_length_too_big.glb", "glb", "header length larger than the file", "reject", glb(total=1 << 31))
add("glb_total_length_too_small.glb", "glb", "header length 20 (cuts the JSON chunk)", "reject", glb(total=20))
add("glb_json_length_u32_max.glb", "glb", "JSON chunk length 0xFFFFFFFF", "reject", glb(jlen=0xFFFFFFFF))
add("glb_bin_length_u32_max.glb", "glb", "BIN chunk length 0xFFFFFFFF", "reject", glb(blen=0xFFFFFFFF))
add("glb_bin_length_short.glb", "glb", "BIN chunk shorter than buffer 0's byteLength", "reject", glb(blen=16))
add("glb_header_only.glb", "glb", "only the 12-byte header", "reject", glb()[:12])
add("glb_magic_only.glb", "glb", "only the magic", "reject", b"glTF")
add("glb_truncated_json.glb", "glb", "cut inside the JSON chunk", "reject", glb()[:60])
add("glb_truncated_bin.glb", "glb", "cut inside the BIN chunk", "reject", glb()[:-10])
add("glb_no_bin_chunk.glb", "glb", "a buffer without uri and no BIN chunk", "reject", glb(drop_bin=True))
add("glb_version_1.glb", "glb", "container version 1", "reject", glb(version=1))
add("glb_chunk_type_wrong.glb", "glb", "first chunk type BIN instead of JSON", "reject", glb(jtype=b"BIN\0"))
add("glb_json_not_utf8.glb", "glb", "JSON chunk of invalid UTF-8", "reject", glb_bytes(b"\xff" * 40, b"\0" * 60))
add("glb_external_uri.glb", "glb", "a GLB whose buffer has an external uri", "reject", glb(mutate=setp(["buffers", 0, "uri"], "/etc/passwd")))
add("glb_bin_length_unaligned.glb", "glb", "BIN chunk length not a multiple of 4", "reject", glb(blen=57))

def main():
    for f in os.listdir(HERE):
        if f.split(".")[-1] in ("obj", "off", "ply", "gltf", "glb"):
            os.remove(os.path.join(HERE, f))
    seen = set()
    rows = ["file\tformat\tattack\texpect"]
    total = 0
    for name, fmt, attack, expect, data in ENTRIES:
        assert name not in seen, name
        assert data not in seen, "duplicate content " + name
        seen.add(name)
        seen.add(data)
        with open(os.path.join(HERE, name), "wb") as fh:
            fh.write(data)
        total += len(data)
        rows.append("\t".join([name, fmt, attack, expect]))
    with open(os.path.join(HERE, "NOTES.tsv"), "w") as fh:
        fh.write("\n".join(rows) + "\n")
    print("%d files, %d bytes" % (len(ENTRIES), total))

main()
