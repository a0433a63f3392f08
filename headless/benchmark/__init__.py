"""The benchmark (not shipped in the extension): synthetic changing rooms in the 3RScan
layout with exact ground truth (:mod:`.rooms`) and the evaluator (:mod:`.evaluate`)."""
