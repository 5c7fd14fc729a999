"""Problem files in the formats the field uses: robometrics / cuRobo YAML, MπNets test pickles."""
