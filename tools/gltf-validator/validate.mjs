// Validate glTF/GLB files with the Khronos glTF-Validator (the npm package pinned in
// package.json).  Usage: node validate.mjs FILE.glb [FILE ...]   ("-" reads stdin)
// Prints one JSON report per file (the validator's own report, one line each) and exits
// 0 when every file has 0 errors, 1 otherwise, 2 on a usage / read problem.
import { readFileSync } from "node:fs";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const validator = require("gltf-validator");

const files = process.argv.slice(2);
if (files.length === 0) {
  process.stderr.write("usage: node validate.mjs FILE.glb [FILE ...]\n");
  process.exit(2);
}
let failed = false;
for (const file of files) {
  let bytes;
  try {
    bytes = new Uint8Array(readFileSync(file === "-" ? 0 : file));
  } catch (err) {
    process.stderr.write(`validate.mjs: cannot read ${file}: ${err.message}\n`);
    process.exit(2);
  }
  const report = await validator.validateBytes(bytes, {
    uri: file,
    maxIssues: 0,
    writeTimestamp: false,
    // a GLB must be self-contained: any external resource is an error here
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
  });
  report.validatorVersion = validator.version();
  process.stdout.write(JSON.stringify(report) + "\n");
  if (report.issues.numErrors > 0) failed = true;
}
process.exit(failed ? 1 : 0);
