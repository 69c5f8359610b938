// Print Foxglove's published JSON schemas (@foxglove/schemas) named on the command line,
// as one JSON object {"foxglove.X": schema}, for tests/test_foxglove_schemas.py.
// Usage: node foxglove-schemas.mjs foxglove.FrameTransform foxglove.Log
import * as schemas from "@foxglove/schemas/jsonschema.js";

const out = {};
for (const name of process.argv.slice(2)) {
  const schema = schemas[name.replace(/^foxglove\./, "")];
  if (schema === undefined) {
    console.error(`@foxglove/schemas has no ${name}`);
    process.exit(1);
  }
  out[name] = schema;
}
console.log(JSON.stringify(out));
