// Runs the Khronos glTF-Validator on local glTF/GLB files.
// Usage: node validate.mjs FILE [FILE...]
// Prints one JSON array to stdout: the validator's report for each FILE, in order. Exits 2 on bad usage or
// when a file cannot be read or parsed at all (the message goes to stderr).
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import validator from 'gltf-validator';

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node validate.mjs FILE [FILE...]');
  process.exit(2);
}

async function validateFile(file) {
  const bytes = new Uint8Array(await readFile(file));
  const externalResourceFunction = async (uri) =>
    new Uint8Array(await readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))));
  return validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 0,
    writeTimestamp: false,
    externalResourceFunction,
  });
}

try {
  const reports = [];
  for (const file of files) reports.push(await validateFile(file));
  process.stdout.write(JSON.stringify(reports));
} catch (err) {
  console.error(`glTF-Validator failed: ${err}`);
  process.exit(2);
}
