"""The LOReL annotation service: episode catalogue, assignment queue, annotator/admin pages, export."""
