// Khronos glTF-Validator on one GLB or glTF file.
// Usage: node validate.mjs FILE   -> prints the JSON report on stdout; exit 0 when the
// report has no errors, 1 when it has errors, 2 when the file cannot be read or parsed.
import { readFileSync } from "node:fs";
import { basename } from "node:path";
import validator from "gltf-validator";

const path = process.argv[2];
if (!path) {
  console.error("usage: node validate.mjs FILE.glb");
  process.exit(2);
}
let bytes;
try {
  bytes = new Uint8Array(readFileSync(path));
} catch (err) {
  console.error(`cannot read ${path}: ${err.message}`);
  process.exit(2);
}
try {
  // maxIssues 0: report every issue, so a test failure shows all of them at once.
  const report = await validator.validateBytes(bytes, { uri: basename(path), maxIssues: 0, writeTimestamp: false });
  // exitCode, not exit(): exit() would cut a long report still queued for a pipe.
  process.exitCode = report.issues.numErrors > 0 ? 1 : 0;
  console.log(JSON.stringify(report, null, 2));
} catch (err) {
  console.error(`glTF-Validator could not parse ${path}: ${err}`);
  process.exitCode = 2;
}
