function reference_case(name, outfile)
%REFERENCE_CASE  MATPOWER runopf reference result for one data-folder file.
%   REFERENCE_CASE(NAME, OUTFILE) loads NAME with loadcase, runs MATPOWER's
%   AC OPF (runopf, MIPS) and writes a JSON record to OUTFILE.
%
%   Attempts, in this order, until one succeeds:
%     'tight'                        MIPS tolerances 1e-9
%     'default'                      MIPS default tolerances
%     'tight+start3+step_control'    as 'tight'   + opf.start 3, mips.step_control 1
%     'default+start3+step_control'  as 'default' + opf.start 3, mips.step_control 1
%
%   record.status is one of 'solved', 'fails', 'not_a_case', 'no_gencost',
%   'error' (unexpected error outside runopf).
%
%   Driven by make_reference.py (one Octave process per case).

rec = struct();
rec.name = name;
try
  rec = do_case(name, rec);
catch err
  rec.status = 'error';
  rec.message = err.message;
end
write_json(rec, outfile);
end

%% ------------------------------------------------------------------------
function rec = do_case(name, rec)
define_constants;

try
  mpc = loadcase(name);
catch err
  rec.status = 'not_a_case';
  rec.message = err.message;
  return;
end
if ~isstruct(mpc) || ~all(isfield(mpc, {'bus', 'gen', 'branch'}))
  rec.status = 'not_a_case';
  rec.message = sprintf('loadcase returned a %s, not a struct with bus, gen, branch', ...
                        class(mpc));
  return;
end

rec.n_bus = size(mpc.bus, 1);
rec.n_gen = size(mpc.gen, 1);
rec.n_branch = size(mpc.branch, 1);
rec.has_dcline = isfield(mpc, 'dcline') && ~isempty(mpc.dcline);
have_gencost = isfield(mpc, 'gencost') && ~isempty(mpc.gencost);
if have_gencost
  rec.has_pwl = any(mpc.gencost(:, MODEL) == PW_LINEAR);
  rec.has_reactive_cost = size(mpc.gencost, 1) > size(mpc.gen, 1);
else
  rec.has_pwl = false;
  rec.has_reactive_cost = false;
  rec.status = 'no_gencost';
  rec.message = 'case has no gencost, runopf cannot run it';
  return;
end

tight = {'mips.feastol', 1e-9, 'mips.gradtol', 1e-9, ...
         'mips.comptol', 1e-9, 'mips.costtol', 1e-9};
robust = {'opf.start', 3, 'mips.step_control', 1};
base = {'verbose', 0, 'out.all', 0, 'opf.ac.solver', 'MIPS'};
labels = {'tight', 'default', 'tight+start3+step_control', ...
          'default+start3+step_control'};
optsets = {[base tight], base, [base tight robust], [base robust]};

attempts = cell(1, numel(labels));
r = [];
solved = false;
for k = 1:numel(labels)
  a = struct('options', labels{k}, 'success', false, 'f', [], 'message', '', ...
             'exitflag', [], 'iterations', []);
  try
    mpopt = mpoption(optsets{k}{:});
    r = runopf(mpc, mpopt);
    a.success = logical(r.success);
    a.f = r.f;
    if isfield(r, 'raw') && isfield(r.raw, 'info')
      a.exitflag = r.raw.info;          %% MIPS: 1 converged, 0 max iter, -1 numerically failed
    end
    if isfield(r, 'raw') && isfield(r.raw, 'output')
      if isfield(r.raw.output, 'message')
        a.message = r.raw.output.message;
      end
      if isfield(r.raw.output, 'iterations')
        a.iterations = r.raw.output.iterations;
      end
    end
  catch err
    a.message = ['error: ' err.message];
  end
  attempts{k} = a;
  if a.success
    solved = true;
    break;
  end
end
rec.attempts = attempts(1:k);

if ~solved
  rec.status = 'fails';
  return;
end

rec.status = 'solved';
rec.options = labels{k};
rec.f = r.f;
rec.f_repr = sprintf('%.17g', r.f);     %% exact decimal for the driver
rec.et = r.et;
if isfield(r, 'raw') && isfield(r.raw, 'output') && isfield(r.raw.output, 'iterations')
  rec.iterations = r.raw.output.iterations;
end
%% num2cell so that 1-element and empty columns still encode as JSON arrays
rec.bus = struct( ...
  'bus_i', {num2cell(r.bus(:, BUS_I))}, ...
  'type',  {num2cell(r.bus(:, BUS_TYPE))}, ...
  'vm',    {num2cell(r.bus(:, VM))}, ...
  'va',    {num2cell(r.bus(:, VA))}, ...
  'lam_p', {num2cell(r.bus(:, LAM_P))}, ...
  'lam_q', {num2cell(r.bus(:, LAM_Q))});
rec.gen = struct( ...
  'gen_bus', {num2cell(r.gen(:, GEN_BUS))}, ...
  'pg',      {num2cell(r.gen(:, PG))}, ...
  'qg',      {num2cell(r.gen(:, QG))}, ...
  'status',  {num2cell(r.gen(:, GEN_STATUS))});
end

%% ------------------------------------------------------------------------
function write_json(rec, outfile)
%% jsonencode turns Inf/NaN into null (ConvertInfAndNaN defaults to true)
txt = jsonencode(rec, 'ConvertInfAndNaN', true);
fid = fopen(outfile, 'w');
if fid < 0
  error('reference_case: cannot open %s for writing', outfile);
end
fputs(fid, txt);
fclose(fid);
end
