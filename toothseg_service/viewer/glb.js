// A small reader for binary glTF 2.0 (GLB): enough for the GLB that the service writes
// (one mesh, one triangle primitive) and for most single-mesh GLBs.  It returns typed arrays;
// viewer.js builds the three.js geometry from them.

const MAGIC = 0x46546c67; // "glTF"
const JSON_CHUNK = 0x4e4f534a;
const BIN_CHUNK = 0x004e4942;
const COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
const TYPED = {
  5120: Int8Array, 5121: Uint8Array, 5122: Int16Array, 5123: Uint16Array,
  5125: Uint32Array, 5126: Float32Array,
};

export function parseGlb(buffer) {
  const dv = new DataView(buffer);
  if (buffer.byteLength < 20 || dv.getUint32(0, true) !== MAGIC) {
    throw new Error('not a GLB file (no glTF magic)');
  }
  if (dv.getUint32(4, true) !== 2) throw new Error('only glTF 2.0 GLB files are supported');
  let offset = 12;
  let json = null;
  let bin = null;
  while (offset + 8 <= buffer.byteLength) {
    const length = dv.getUint32(offset, true);
    const type = dv.getUint32(offset + 4, true);
    const start = offset + 8;
    if (type === JSON_CHUNK) json = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, start, length)));
    else if (type === BIN_CHUNK) bin = new Uint8Array(buffer, start, length);
    offset = start + length;
  }
  if (!json) throw new Error('GLB has no JSON chunk');
  const prim = json.meshes?.[0]?.primitives?.[0];
  if (!prim || (prim.mode ?? 4) !== 4) throw new Error('GLB has no triangle mesh');

  function accessor(index) {
    const acc = json.accessors[index];
    const view = json.bufferViews[acc.bufferView];
    const Typed = TYPED[acc.componentType];
    const n = COMPONENTS[acc.type];
    const size = Typed.BYTES_PER_ELEMENT;
    const base = bin.byteOffset + (view.byteOffset || 0) + (acc.byteOffset || 0);
    const stride = view.byteStride || n * size;
    const out = new Typed(acc.count * n);
    if (stride === n * size && base % size === 0) {
      out.set(new Typed(bin.buffer, base, acc.count * n));
      return out;
    }
    const src = new DataView(bin.buffer);
    const get = {
      1: (o) => (Typed === Int8Array ? src.getInt8(o) : src.getUint8(o)),
      2: (o) => (Typed === Int16Array ? src.getInt16(o, true) : src.getUint16(o, true)),
      4: (o) => (Typed === Float32Array ? src.getFloat32(o, true) : src.getUint32(o, true)),
    }[size];
    for (let i = 0; i < acc.count; i++) {
      for (let c = 0; c < n; c++) out[i * n + c] = get(base + i * stride + c * size);
    }
    return out;
  }

  const positions = Float32Array.from(accessor(prim.attributes.POSITION));
  const nv = positions.length / 3;
  let indices;
  if (prim.indices !== undefined) indices = Uint32Array.from(accessor(prim.indices));
  else indices = Uint32Array.from({ length: nv }, (_, i) => i);
  const normals = prim.attributes.NORMAL !== undefined ? Float32Array.from(accessor(prim.attributes.NORMAL)) : null;
  return { positions, normals, indices, extras: json.extras || {} };
}
