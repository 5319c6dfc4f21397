// Validate a glTF/GLB file with the Khronos glTF-Validator and print its JSON report.
//
// Usage: node validate_gltf.mjs FILE [NODE_MODULES_DIR]
//
// gltf-validator is resolved from NODE_MODULES_DIR (argument, else the
// SCANRIG_NODE_MODULES environment variable, else normal Node resolution), so
// the script works from an installed scanrig package whose node_modules lives
// in the repository checkout.  Exit status: 0 when a report was printed
// (whatever it contains), 2 when the validator could not be loaded, 3 when the
// file could not be read or parsed at all.
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [file, modulesArg] = process.argv.slice(2);
if (!file) {
  console.error("usage: node validate_gltf.mjs FILE [NODE_MODULES_DIR]");
  process.exit(64);
}
const modulesDir = modulesArg || process.env.SCANRIG_NODE_MODULES || "";
const require = createRequire(import.meta.url);

let validator;
try {
  validator = modulesDir ? require(path.join(path.resolve(modulesDir), "gltf-validator"))
                         : require("gltf-validator");
} catch (err) {
  console.error(`cannot load the npm package gltf-validator from ${modulesDir || "the default Node path"}: ${err.message}`);
  process.exit(2);
}

const fullpath = path.resolve(file);
let data;
try {
  data = await readFile(fullpath);
} catch (err) {
  console.error(`${file}: ${err.message}`);
  process.exit(3);
}

try {
  const report = await validator.validateBytes(new Uint8Array(data), {
    uri: path.basename(fullpath),
    maxIssues: 0,
    writeTimestamp: false,
    externalResourceFunction: async (uri) =>
      new Uint8Array(await readFile(path.resolve(path.dirname(fullpath), decodeURIComponent(uri)))),
  });
  process.stdout.write(JSON.stringify(report));
} catch (err) {
  console.error(`${file}: the validator could not process the file: ${err}`);
  process.exit(3);
}
