// Validates glTF/GLB files with the Khronos glTF validator and prints one JSON
// line per file: {"file", "errors", "warnings", "infos", "messages"}.
// Usage: node gltf_validate.mjs VALIDATOR_PACKAGE_DIR FILE...
// Exits 0 when every file has no errors, 1 otherwise, 2 on bad usage.
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [packageDir, ...files] = process.argv.slice(2);
if (!packageDir || files.length === 0) {
  console.error("usage: node gltf_validate.mjs VALIDATOR_PACKAGE_DIR FILE...");
  process.exit(2);
}
const require = createRequire(path.join(path.resolve(packageDir), "index.js"));
const validator = require(path.resolve(packageDir));

let failed = false;
for (const file of files) {
  const bytes = new Uint8Array(await readFile(file));
  const dir = path.dirname(file);
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 100,
    externalResourceFunction: (uri) =>
      readFile(path.join(dir, decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
  const issues = report.issues;
  if (issues.numErrors > 0) failed = true;
  console.log(
    JSON.stringify({
      file,
      errors: issues.numErrors,
      warnings: issues.numWarnings,
      infos: issues.numInfos,
      messages: issues.messages.map((m) => `${m.severity} ${m.code} ${m.pointer ?? ""}: ${m.message}`),
    }),
  );
}
process.exit(failed ? 1 : 0);
